"""First call of the per-texel solver in a fresh process, cold and with the persistent cache.

Each measurement is its own process (a fresh JAX): ``fit_texels`` of ``--texels`` random
tables of 64 pairs, timed from the call to its result. Cold: an empty cache folder;
warm: the same folder again, where the first process left the executable
(:func:`microfit.cache.enable_persistent_cache`, which ``microfit fit-maps``
switches on). Prints the first-call seconds and the compile counters of each process.

Usage::

    python -m benchmarks.bench_maps_first_call --models iso,aniso --dtype float64
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import json, sys, time
import jax
from benchmarks.bench_maps import make_tables
import microfit
from microfit.cache import COMPILE_STATS, enable_persistent_cache
from microfit.maps import SolverConfig, fit_texels
enable_persistent_cache({cache!r})
model = microfit.Model(anisotropic={aniso!r})
wi, wo, y, _ = make_tables(model, {texels!r}, 64)
t0 = time.perf_counter()
jax.block_until_ready(fit_texels(y, wi, wo, config=SolverConfig(model, dtype={dtype!r})))
print(json.dumps(dict(first_s=time.perf_counter() - t0, **COMPILE_STATS)))
"""


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default="iso,aniso")
    p.add_argument("--dtype", default="float64")
    p.add_argument("--texels", type=int, default=4096)
    args = p.parse_args(argv)
    root = str(Path(__file__).resolve().parents[1])
    for kind in args.models.split(","):
        with tempfile.TemporaryDirectory() as cache:
            for run in ("cold", "warm cache"):
                code = CHILD.format(cache=cache, aniso=kind == "aniso",
                                    texels=args.texels, dtype=args.dtype)
                proc = subprocess.run([sys.executable, "-c", code], capture_output=True,
                                      text=True, check=True, cwd=root)
                out = proc.stdout.strip().splitlines()[-1]
                r = json.loads(out)
                print(f"{kind} {args.dtype} {run}: first call {r['first_s']:.2f} s "
                      f"(compiled {r['count']}, {r['seconds']:.2f} s; loaded {r['loaded']}, "
                      f"{r['load_seconds']:.2f} s)", flush=True)


if __name__ == "__main__":
    main()
