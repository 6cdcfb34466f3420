"""Fit a whole capture: tiles streamed through the solver, checkpointed, maps written last.

Memory is bounded by one tile (its samples, ``tile texels x images x channels`` floats, and
the solver's lanes; while the maps are assembled, one tile's results): the capture and the
maps are never held whole. Each finished tile is checkpointed (:mod:`microfit.maps.tiles`);
a killed run, started again with the same command, fits only the tiles that are missing.

fit-maps owns its output folder. Before any work, :func:`check_out_dir` refuses a folder
that holds one of the capture's inputs (the capture folder itself, say), a finished fit
(without ``force``) or files that are not a fit-maps result (without ``force``). The maps
are written into a fresh sibling folder and swapped in whole once every tile is done
(``renameat2(RENAME_EXCHANGE)`` where the system has it, else two renames), so a failed or
interrupted run -- with ``force`` too -- leaves the previous finished fit as it was. With
``force``, files of the old folder that are not outputs of either fit are carried over.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from ..io.atomic import exchange_directories
from ..model import Model
from ..solve import SolverConfig
from .texels import fit_texels
from .capture import Capture, read_capture
from .rig import RigCapture
from .sharding import texel_sharding
from ..params import SPECS
from .tiles import CHECKPOINT_DIR, Checkpoint, TileLayout, plan_tiles, run_identity
from .writer import LACK_ARRAYS, MANIFEST_NAME, read_manifest_files, write_maps

__all__ = ["fit_maps", "MapsResult", "DEFAULT_TILE_TEXELS", "OutDirError", "check_out_dir",
           "input_digests"]

#: Texels per tile (rounded to whole rows): ~64k samples x channels per MB of float32.
DEFAULT_TILE_TEXELS = 8192


class MapsResult(dict):
    """The ``maps.json`` manifest of a finished fit (a dict), for the process that wrote it."""


def _pad(a, n):
    """Pad the leading axis of ``a`` to ``n`` by repeating its last entry."""
    if a.shape[0] == n:
        return a
    return np.concatenate([a, np.repeat(a[-1:], n - a.shape[0], axis=0)])


class OutDirError(ValueError):
    """An output folder fit-maps may not write into (the message names it and why)."""


class OutDirPlan(NamedTuple):
    """What :func:`check_out_dir` found: the folder's real path and the entries of a
    previous finished fit (its ``maps.json`` and the files it lists)."""

    real: Path
    previous: frozenset


def _inputs(cap):
    """The files a capture reads (manifest or array file, images, frame maps)."""
    files = [cap.source] if cap.source is not None else []
    files += [im.file for im in cap.images if im.file is not None]
    files += [p for p in (cap.normal_map, cap.tangent_map) if p is not None]
    return files


def check_out_dir(out, cap, *, force=False):
    """Check ``out`` before any work; the one place of fit-maps' output-path rules.

    Raises :class:`OutDirError` when ``out`` exists and is not a folder, when it holds one
    of the capture's inputs (by real path, whatever ``force``), when it holds a finished fit
    or files that are not fit-maps outputs (unless ``force``). Returns an :class:`OutDirPlan`.
    """
    out = Path(out)
    if os.path.lexists(out) and not out.is_dir():
        raise OutDirError(f"--out-dir {out}: exists and is not a folder")
    real = Path(os.path.realpath(out))
    for file in _inputs(cap):
        inside = Path(os.path.realpath(file))
        if inside == real or real in inside.parents:
            raise OutDirError(f"--out-dir {out}: holds the capture's input {file}; choose a "
                              "folder of its own for the maps")
    previous = frozenset()
    if not out.is_dir():
        return OutDirPlan(real, previous)
    names = {p.name for p in out.iterdir()} - {CHECKPOINT_DIR}
    if MANIFEST_NAME in names:
        if not force:
            raise OutDirError(f"{out / MANIFEST_NAME}: a finished fit is already there (use "
                              "--force to fit again)")
        previous = frozenset({MANIFEST_NAME, *read_manifest_files(out / MANIFEST_NAME)})
    foreign = sorted(names - previous)
    if foreign and not force:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3
                                          else "")
        raise OutDirError(f"--out-dir {out}: holds files that are not a fit-maps result "
                          f"({shown}); use --force to replace them, or an empty folder")
    return OutDirPlan(real, previous)


def _file_digest(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def input_digests(cap):
    """SHA-256 of every input that matters, by content (bytes, not size and mtime): the
    manifest, each image and frame map, or an array capture's arrays and directions."""
    if cap.source is not None and cap.source.suffix == ".json":
        return {"manifest": _file_digest(cap.source),
                "images": [_file_digest(im.file) for im in cap.images],
                "frames": [None if p is None else _file_digest(p)
                           for p in (cap.normal_map, cap.tangent_map)]}
    h = hashlib.sha256()
    for key in sorted(cap.arrays):
        h.update(key.encode())
        h.update(np.ascontiguousarray(cap.arrays[key]).tobytes())
    for im in cap.images:
        h.update(np.concatenate([im.light, im.view, [im.irradiance]]).tobytes())
    return {"arrays": h.hexdigest()}


def _layout(model, channels):
    """The arrays of a checkpoint tile and their trailing shapes."""
    arrays = {}
    for name in model.param_names:
        trailing = (len(channels),) if SPECS[name].colour else ()
        arrays[name] = arrays[name + ".stderr"] = trailing
    for name in ("objective", "dof", "converged", "identifiable", "max_vif", "unfitted",
                 *LACK_ARRAYS):
        arrays[name] = ()
    return TileLayout(arrays)


def _swap_in(stage, out, plan, written):
    """Make ``stage`` the output folder; carry over the old folder's files that are neither
    the previous fit's nor this one's (only there with ``force``); drop the old folder."""
    exchange_directories(stage, out)
    old = stage  # now the previous folder
    for entry in old.iterdir():
        name = entry.name
        if name in plan.previous or name in written or name == CHECKPOINT_DIR:
            continue
        os.rename(entry, out / name)
    shutil.rmtree(old, ignore_errors=True)


def fit_maps(capture, out_dir, model=Model(), *, dtype="float32", steps=None,
             tile_texels=DEFAULT_TILE_TEXELS, force=False, progress=None, devices=None,
             distributed=False):
    """Fit ``model`` to every texel of ``capture`` and write the maps into ``out_dir``.

    Parameters
    ----------
    capture : str, Path or Capture
        A capture manifest (``/1`` or a rig's ``/2``), an ``.npz`` array form, a
        :class:`Capture` or a :class:`~microfit.maps.rig.RigCapture`.
    out_dir : str or Path
        Output folder (created; owned by fit-maps, see the module notes and
        :func:`check_out_dir`); see :mod:`microfit.maps.writer` for its files.
    model : microfit.Model
        Schlick Fresnel; isotropic or anisotropic, with or without diffuse.
    dtype : {"float32", "float64"}
    steps : int, optional
        Solver steps per texel (default by model kind, :class:`SolverConfig`).
    tile_texels : int
        Texels per tile, rounded to whole rows.
    force : bool
        Replace a finished fit and foreign files of ``out_dir`` (only once the new maps are
        complete), discard another run's checkpoints or damaged tiles.
    progress : callable, optional
        ``progress(n, resumed, total)``: ``n`` texels just finished, ``resumed`` true for
        tiles found in the checkpoints (all reported first), then ``n = 0`` once when the
        fitting starts; ``total`` the texels of this process's tiles (for a progress bar
        whose rate counts only the texels fitted in this run).
    devices : sequence of jax.Device, optional
        Devices the texel axis is split over (default: all local devices).
    distributed : bool
        Several processes (``jax.distributed.initialize`` called before): each fits the
        tiles ``i`` with ``i % process_count == process_index``; after a barrier, process 0
        writes the maps. The output folder must be shared.

    Returns
    -------
    MapsResult or None
        The manifest (None on processes other than 0).

    Raises
    ------
    OutDirError, CheckpointError, CaptureError, ExrError
        Bad output folder, checkpoints of another run, unusable input (nothing written
        before the checks).
    """
    cap = capture if isinstance(capture, (Capture, RigCapture)) else read_capture(capture)
    out = Path(out_dir)
    config = SolverConfig(model, steps=steps, dtype=dtype)
    plan = check_out_dir(out, cap, force=force)
    out = plan.real  # a link to a folder: the folder is what gets swapped
    pid, nproc = (jax.process_index(), jax.process_count()) if distributed else (0, 1)
    sharding = texel_sharding(devices)
    rows = max(1, int(tile_texels) // cap.width)
    tiles = plan_tiles(cap.height, rows)
    lanes = -(-rows * cap.width // sharding.n_devices) * sharding.n_devices
    settings = {"model": asdict(model), "dtype": dtype, "steps": config.steps,
                "step_tol": config.step_tol, "tile_rows": rows,
                "size": [cap.height, cap.width], "channels": list(cap.channels),
                "images": cap.n_images}
    key = run_identity(settings, input_digests(cap))
    layout = _layout(model, cap.channels)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = Checkpoint(out, key, settings)
    done = checkpoint.open(tiles, cap.width, layout, force=force) if pid == 0 else None
    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("microfit-maps-open")
        done = checkpoint.open(tiles, cap.width, layout, force=False)
    t_start = time.perf_counter()
    fitted = 0
    mine = [t for t in tiles if t.index % nproc == pid]
    total = sum(t.n_texels(cap.width) for t in mine)
    for tile in mine:
        if tile.index in done and progress:
            progress(tile.n_texels(cap.width), True, total)
    if progress and any(t.index not in done for t in mine):
        progress(0, False, total)  # fitting starts (a bar's clock starts here)
    for tile in mine:
        if tile.index in done:
            continue
        checkpoint.save(tile.index, _fit_tile(cap, tile, lanes, config, sharding))
        n = tile.n_texels(cap.width)
        fitted += n
        if progress:
            progress(n, False, total)
    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("microfit-maps-tiles")
        if pid != 0:
            return None
    dropped = {}
    for tile in tiles:
        for name in checkpoint.names(tile.index):
            if name.startswith("dropped."):
                reason = name.split(".", 1)[1]
                dropped[reason] = dropped.get(reason, 0) + int(checkpoint.load(tile.index, name))
    import microfit

    info = {"source": {"capture": str(cap.source) if cap.source else None,
                       "images": cap.n_images, "dropped_samples": dropped,
                       "identity_sha256": key},
            "solver": {"name": "microfit.maps", "dtype": dtype, "steps": config.steps,
                       "step_tol": config.step_tol, "tile_rows": rows,
                       "devices": sharding.n_devices, "processes": nproc},
            "software": {"microfit": microfit.__version__, "jax": jax.__version__},
            "timing": {"fitted_texels_this_run": fitted,
                       "wall_s_this_run": round(time.perf_counter() - t_start, 3)}}
    stage = out.parent / f".{out.name}.fit-maps-new-{secrets.token_hex(4)}"
    stage.mkdir()
    try:
        doc = write_maps(stage, model, cap.height, cap.width, cap.channels, tiles, checkpoint,
                         info)
        written = {p.name for p in stage.iterdir()}
        _swap_in(stage, out, plan, written)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return MapsResult(doc)


def _fit_tile(cap, tile, lanes, config, sharding):
    """The checkpoint arrays of one tile. A texel without a usable sample (or with no
    residual degree of freedom left) is not a fit: its standard errors and lack-of-fit test
    are NaN, its ``converged`` and ``identifiable`` 0 and ``unfitted`` 1, whatever the
    solver returned. A texel that fails the lack-of-fit test is not converged
    (:class:`~microfit.solve.TexelFit`)."""
    band = cap.read_rows(tile.first, tile.last)
    n = tile.n_texels(cap.width)
    y, weight = _pad(band.y, lanes), _pad(band.weight, lanes)
    wi, wo = band.wi, band.wo
    if wi.ndim == 3:
        wi, wo = _pad(wi, lanes), _pad(wo, lanes)
    res = jax.device_get(fit_texels(y, wi, wo, weight, config=config, sharding=sharding))
    samples = band.weight.reshape(n, -1).sum(axis=1)
    dof = np.asarray(res.dof)[:n]
    unfitted = (samples == 0) | ~(dof > 0)
    arrays = {}
    for name, v in res.params.items():
        err = np.array(res.stderr[name][:n])
        err[unfitted] = np.nan
        arrays[name] = np.asarray(v)[:n]
        arrays[name + ".stderr"] = err
    lack = res.lack_of_fit
    arrays["lack_of_fit"] = np.where(unfitted, np.nan, lack.ratio[:n]).astype(np.float32)
    arrays["lack_of_fit.p_value"] = np.where(unfitted, np.nan, lack.p_value[:n])
    arrays["lack_of_fit.flag"] = np.where(unfitted, 0, lack.flag[:n]).astype(np.float32)
    arrays.update(objective=res.objective[:n], dof=dof,
                  converged=np.where(unfitted, 0, res.converged[:n]).astype(np.float32),
                  identifiable=np.where(unfitted, 0, res.identifiable[:n]).astype(np.float32),
                  max_vif=res.max_vif[:n], unfitted=unfitted.astype(np.float32))
    for reason, count in band.dropped.items():
        arrays[f"dropped.{reason}"] = np.asarray(count, np.int64)
    return arrays
