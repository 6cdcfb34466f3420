"""Fit a whole capture: tiles streamed through the solver, checkpointed, maps written last.

Memory is bounded by one tile (its samples, ``tile texels x images x channels`` floats, and
the solver's lanes; while the maps are assembled, one tile's results): the capture and the
maps are never held whole. Each finished tile is checkpointed (:mod:`microfit.maps.tiles`);
a killed run, started again with the same command, fits only the tiles that are missing,
and the maps and their manifest appear only once every tile is done
(:mod:`microfit.maps.writer`).
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import jax
import numpy as np

from ..model import Model
from ..solve import SolverConfig
from .texels import fit_texels
from .capture import Capture, read_capture
from .sharding import texel_sharding
from .tiles import Checkpoint, plan_tiles, run_key
from .writer import MANIFEST_NAME, write_maps

__all__ = ["fit_maps", "MapsResult", "DEFAULT_TILE_TEXELS"]

#: Texels per tile (rounded to whole rows): ~64k samples x channels per MB of float32.
DEFAULT_TILE_TEXELS = 8192


class MapsResult(dict):
    """The ``maps.json`` manifest of a finished fit (a dict), for the process that wrote it."""


def _pad(a, n):
    """Pad the leading axis of ``a`` to ``n`` by repeating its last entry."""
    if a.shape[0] == n:
        return a
    return np.concatenate([a, np.repeat(a[-1:], n - a.shape[0], axis=0)])


def fit_maps(capture, out_dir, model=Model(), *, dtype="float32", steps=None,
             tile_texels=DEFAULT_TILE_TEXELS, force=False, progress=None, devices=None,
             distributed=False):
    """Fit ``model`` to every texel of ``capture`` and write the maps into ``out_dir``.

    Parameters
    ----------
    capture : str, Path or Capture
        A capture manifest, an ``.npz`` array form, or a :class:`Capture`.
    out_dir : str or Path
        Output folder (created); see :mod:`microfit.maps.writer` for its files.
    model : microfit.Model
        Schlick Fresnel; isotropic or anisotropic, with or without diffuse.
    dtype : {"float32", "float64"}
    steps : int, optional
        Solver steps per texel (default by model kind, :class:`SolverConfig`).
    tile_texels : int
        Texels per tile, rounded to whole rows.
    force : bool
        Overwrite finished maps, discard another run's checkpoints.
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
    """
    cap = capture if isinstance(capture, Capture) else read_capture(capture)
    out = Path(out_dir)
    config = SolverConfig(model, steps=steps, dtype=dtype)
    if (out / MANIFEST_NAME).exists() and not force:
        raise FileExistsError(f"{out / MANIFEST_NAME}: a finished fit is already there (use "
                              "--force to fit again)")
    pid, nproc = (jax.process_index(), jax.process_count()) if distributed else (0, 1)
    sharding = texel_sharding(devices)
    rows = max(1, int(tile_texels) // cap.width)
    tiles = plan_tiles(cap.height, rows)
    lanes = -(-rows * cap.width // sharding.n_devices) * sharding.n_devices
    settings = {"model": asdict(model), "dtype": dtype, "steps": config.steps,
                "step_tol": config.step_tol, "tile_rows": rows,
                "capture": str(cap.source) if cap.source else None,
                "size": [cap.height, cap.width], "images": cap.n_images,
                # A changed image must not resume into old tiles: size and mtime of each
                # (the frame maps too: a new normal map changes every texel it covers).
                "image_stats": [_stat(im.file) for im in cap.images],
                "frame_stats": [_stat(cap.normal_map), _stat(cap.tangent_map)]}
    key = run_key(cap.source if cap.source and cap.source.suffix == ".json" else None,
                  settings)
    if cap.source is None or cap.source.suffix != ".json":  # arrays: key their content
        settings["content"] = _content_digest(cap)
        key = run_key(None, settings)
    out.mkdir(parents=True, exist_ok=True)
    if force and (out / MANIFEST_NAME).exists() and pid == 0:
        (out / MANIFEST_NAME).unlink()  # nothing may look finished while we refit
    checkpoint = Checkpoint(out, key, settings)
    done = checkpoint.open(force=force) if pid == 0 else None
    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("microfit-maps-open")
        done = checkpoint.open(force=False)
    dropped = {}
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
        band = cap.read_rows(tile.first, tile.last)
        n = tile.n_texels(cap.width)
        y, weight = _pad(band.y, lanes), _pad(band.weight, lanes)
        wi, wo = band.wi, band.wo
        if wi.ndim == 3:
            wi, wo = _pad(wi, lanes), _pad(wo, lanes)
        res = jax.device_get(fit_texels(y, wi, wo, weight, config=config, sharding=sharding))
        arrays = {}
        for name, v in res.params.items():
            arrays[name] = np.asarray(v)[:n]
            arrays[name + ".stderr"] = np.asarray(res.stderr[name])[:n]
        arrays.update(objective=res.objective[:n], dof=res.dof[:n],
                      converged=res.converged[:n].astype(np.float32),
                      identifiable=res.identifiable[:n].astype(np.float32),
                      max_vif=res.max_vif[:n])
        for reason, count in band.dropped.items():
            arrays[f"dropped.{reason}"] = np.asarray(count)
        checkpoint.save(tile.index, arrays)
        fitted += n
        if progress:
            progress(n, False, total)
    if distributed:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("microfit-maps-tiles")
        if pid != 0:
            return None
    for tile in tiles:
        for name in checkpoint.names(tile.index):
            if name.startswith("dropped."):
                reason = name.split(".", 1)[1]
                dropped[reason] = dropped.get(reason, 0) + int(checkpoint.load(tile.index, name))
    import microfit

    info = {"source": {"capture": str(cap.source) if cap.source else None,
                       "images": cap.n_images, "dropped_samples": dropped},
            "solver": {"name": "microfit.maps", "dtype": dtype, "steps": config.steps,
                       "step_tol": config.step_tol, "tile_rows": rows,
                       "devices": sharding.n_devices, "processes": nproc},
            "software": {"microfit": microfit.__version__, "jax": jax.__version__},
            "timing": {"fitted_texels_this_run": fitted,
                       "wall_s_this_run": round(time.perf_counter() - t_start, 3)}}
    doc = write_maps(out, model, cap.height, cap.width, cap.channels, tiles, checkpoint, info,
                     force=True)
    checkpoint.remove()
    return MapsResult(doc)


def _stat(path):
    if path is None:
        return None
    st = Path(path).stat()
    return [st.st_size, st.st_mtime_ns]


def _content_digest(cap):
    import hashlib

    h = hashlib.sha256()
    for key in sorted(cap.arrays):
        h.update(key.encode())
        h.update(np.ascontiguousarray(cap.arrays[key]).tobytes())
    for im in cap.images:
        h.update(np.concatenate([im.light, im.view, [im.irradiance]]).tobytes())
    return h.hexdigest()
