"""Regenerate the example measurement tables in examples/data/ (byte for byte).

Run: ``python examples/make_example_data.py`` (``--out DIR`` writes elsewhere, e.g. to compare).
Each table comes with its JSON truth sidecar (``X.csv`` -> ``X.truth.json``); the same seeds give
the same bytes.

=================================  ==========================================================
file                               what it is
=================================  ==========================================================
gold_goniometer.csv                gold, isotropic GGX; gonioreflectometer, 6 incidences;
                                   log-normal noise (sigma 0.03)
brushed_aluminium_goniometer.csv   brushed aluminium, anisotropic GGX rotated 30 deg;
                                   incidences at 4 azimuths; log-normal noise (sigma 0.03)
rough_plastic_random.csv           blue rough plastic, GGX + Lambertian; random cosine-weighted
                                   pairs; photon noise (exposure 1e4) + sensor floor 1e-3
=================================  ==========================================================
"""

import argparse
from pathlib import Path

from data_synth import generate

HERE = Path(__file__).resolve().parent

#: (file name, generate() keyword arguments).
TABLES = (
    (
        "gold_goniometer.csv",
        dict(material="gold", geometry="goniometer", samples=2000,
             noise="lognormal:sigma=0.03", seed=1),
    ),
    (
        "brushed_aluminium_goniometer.csv",
        dict(material="brushed-aluminium", geometry="goniometer", samples=2000,
             geometry_options=dict(theta_i=[15.0, 30.0, 45.0, 60.0],
                                   phi_i=[0.0, 45.0, 90.0, 135.0]),
             noise="lognormal:sigma=0.03", seed=2),
    ),
    (
        "rough_plastic_random.csv",
        dict(material="rough-plastic", geometry="random", samples=2000,
             geometry_options=dict(sampling="cosine"),
             noise="poisson:exposure=1e4+gaussian:sigma=1e-3", seed=3),
    ),
)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "data",
                        help="output folder (default: examples/data)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, kwargs in TABLES:
        sidecar = generate(output=args.out / name, force=True, **kwargs)
        print(f"{args.out / name}: {sidecar['table']['n_rows']} rows, sha256 "
              f"{sidecar['table']['sha256'][:12]}")


if __name__ == "__main__":
    main()
