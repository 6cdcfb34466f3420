"""microfit.maps end to end: recovery of a synthetic capture, calibrated stderr maps, resume
after an interruption, the fit-maps command, and sharding over two CPU devices."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import microfit
from data_synth.capture import write_capture
from microfit.maps import fit_maps
from microfit.maps.exr import read_exr_rows

MODEL = microfit.Model(anisotropic=True, diffuse=True)
#: 16 x 16 texels in tiles of 4 rows: four tiles of one compiled shape.
OPTIONS = dict(dtype="float32", tile_texels=64)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    manifest = write_capture(root / "capture", 16, seed=1)
    doc = fit_maps(manifest, root / "maps", MODEL, **OPTIONS)
    return root, manifest, doc


def _map(folder, name, channels):
    return read_exr_rows(folder / f"{name}.exr", channels, 0, 15)


def test_maps_recover_the_truth_within_noise(fitted):
    root, _, doc = fitted
    truth = np.load(root / "capture" / "truth.npz")
    masks = _map(root / "maps", "masks", ["converged", "identifiable"])
    assert masks[..., 0].mean() > 0.9
    brushed = truth["alpha_x"] != truth["alpha_y"]
    assert masks[..., 1][brushed].all()  # the brushed region identifies its rotation
    assert doc["summary"]["texels"] == 256 and doc["format"] == "microfit.maps/1"
    for name, chans in (("alpha_x", ["Y"]), ("alpha_y", ["Y"]), ("f0", list("RGB")),
                        ("diffuse_albedo", list("RGB")), ("rotation", ["Y"])):
        got = _map(root / "maps", name, chans)
        err = _map(root / "maps", name, [f"stderr.{c}" for c in chans])
        want = truth[name].reshape(16, 16, -1)
        diff = got - want
        sel = np.ones((16, 16), bool)
        if name == "rotation":  # defined where the texel is anisotropic
            diff = np.mod(diff + np.pi / 2, np.pi) - np.pi / 2
            sel = brushed
        z = (diff / err)[sel]
        assert np.mean(np.abs(z) < 2) >= 0.9, name  # calibrated stderr maps


def test_interrupted_run_resumes_to_the_same_bytes(fitted, tmp_path):
    root, manifest, _ = fitted
    out = tmp_path / "maps"
    calls = []

    def stop_after_two(n):
        calls.append(n)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_maps(manifest, out, MODEL, progress=stop_after_two, **OPTIONS)
    assert not (out / "maps.json").exists() and not list(out.glob("*.exr"))
    assert len(list((out / ".fit-maps").glob("tile_*.npz"))) == 2
    resumed = []
    doc = fit_maps(manifest, out, MODEL, progress=resumed.append, **OPTIONS)
    assert doc["timing"]["fitted_texels_this_run"] == 2 * 64  # only the missing tiles
    assert sum(resumed) == 256
    for name in ("alpha_x", "alpha_y", "rotation", "f0", "diffuse_albedo", "objective",
                 "masks"):
        assert (out / f"{name}.exr").read_bytes() == (root / "maps" / f"{name}.exr").read_bytes()
    assert not (out / ".fit-maps").exists()


def test_other_runs_checkpoints_are_refused(fitted, tmp_path):
    from microfit.maps import CheckpointError

    root, manifest, _ = fitted
    out = tmp_path / "maps"

    def stop(n):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_maps(manifest, out, MODEL, progress=stop, **OPTIONS)
    with pytest.raises(CheckpointError, match="different run"):
        fit_maps(manifest, out, MODEL, steps=5, **OPTIONS)


def test_fit_maps_command(fitted, tmp_path, capsys):
    from microfit.cli import main

    root, manifest, _ = fitted
    out = tmp_path / "cli"
    args = ["fit-maps", str(manifest), "--out-dir", str(out), "--anisotropic", "--diffuse",
            "--tile-texels", "64"]
    assert main(args) == 0
    assert json.loads((out / "maps.json").read_text())["complete"] is True
    assert (out / "f0.exr").read_bytes() == (root / "maps" / "f0.exr").read_bytes()
    capsys.readouterr()
    assert main(args) == 2  # a finished fit is not overwritten without --force
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "maps.json: a finished fit is already there" in err
    assert main(["fit-maps", str(tmp_path / "none.json"), "--out-dir", str(out)]) == 2
    assert "none.json: capture manifest not found" in capsys.readouterr().err


def test_two_devices_give_the_same_results():
    """The texel axis split over two CPU devices: the same masks, and parameters, stderr and
    objective within float32 rounding of one device (XLA:CPU compiles the two-partition
    program differently: last-bit differences, 1e-16 relative in float64)."""
    code = textwrap.dedent("""
        import jax, numpy as np, microfit
        from microfit.maps import SolverConfig, fit_texels, texel_sharding
        assert jax.local_device_count() == 2
        rng = np.random.default_rng(0)
        wi = rng.normal(size=(64, 24, 3)); wi[..., 2] = abs(wi[..., 2]) + 0.2
        wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
        wo = wi[:, ::-1] * np.array([-1, 1, 1])
        y = rng.uniform(0.05, 2.0, (64, 24, 3))
        cfg = SolverConfig(microfit.Model(), dtype="float32")
        two = fit_texels(y, wi, wo, config=cfg, sharding=texel_sharding())
        assert len(two.objective.sharding.device_set) == 2
        one = fit_texels(y, wi, wo, config=cfg,
                         sharding=texel_sharding(jax.local_devices()[:1]))
        for a, b in zip(*(jax.tree_util.tree_leaves(jax.device_get(r)) for r in (two, one))):
            if a.dtype == bool:
                np.testing.assert_array_equal(a, b)
            else:
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        print("ok")
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]


def test_two_processes_write_the_maps_of_one(fitted, tmp_path):
    """Two processes on 127.0.0.1 (jax.distributed), each fitting its own tiles: the same
    maps, byte for byte, as one process (isotropic model: the cheapest compile)."""
    import socket

    root, manifest, _ = fitted
    single = fit_maps(manifest, tmp_path / "one", microfit.Model(), **OPTIONS)
    assert single["summary"]["texels"] == 256
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "dist"
    cmd = [sys.executable, "-m", "microfit.cli", "fit-maps", str(manifest), "--out-dir",
           str(out), "--tile-texels", "64", "-q", "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2", "--process-id"]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen(cmd + [str(i)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    for p in procs:
        _, err = p.communicate(timeout=400)
        assert p.returncode == 0, err[-2000:]
    for name in ("alpha", "f0", "masks", "objective"):
        assert (out / f"{name}.exr").read_bytes() == (tmp_path / "one" / f"{name}.exr").read_bytes()
