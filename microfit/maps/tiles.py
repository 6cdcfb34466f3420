"""Tiles of a capture and their checkpoints: what makes a map fit bounded and resumable.

A tile is a band of ``rows`` image rows (the last one shorter); its texels are padded to a
fixed lane count so every tile runs the same compiled program. A finished tile is saved as
``<out>/.fit-maps/tile_<index>.npz`` (atomically); ``run.json`` beside the tiles records what
the run fits (capture, model, solver settings). A run that finds a matching ``run.json``
skips the tiles already saved; a different one is refused unless forced. Tiles are fitted
independently and deterministically, so a resumed run gives the same bytes as one that was
never interrupted.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write

__all__ = ["Tile", "plan_tiles", "Checkpoint", "CheckpointError", "CHECKPOINT_DIR"]

CHECKPOINT_DIR = ".fit-maps"


class CheckpointError(ValueError):
    """A checkpoint folder that belongs to another run (or cannot be read)."""


@dataclass(frozen=True)
class Tile:
    """Rows ``first..last`` (inclusive) of the capture: tile number ``index``."""

    index: int
    first: int
    last: int

    def n_texels(self, width):
        return (self.last - self.first + 1) * width


def plan_tiles(height, rows):
    """Bands of ``rows`` rows covering ``height`` rows."""
    rows = max(1, min(int(rows), height))
    return [Tile(i, r, min(r + rows, height) - 1) for i, r in enumerate(range(0, height, rows))]


def run_key(capture_path, settings):
    """A digest of what a run fits: the manifest bytes (or the array file) and the settings."""
    h = hashlib.sha256()
    if capture_path is not None:
        h.update(Path(capture_path).read_bytes())
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()


class Checkpoint:
    """The checkpoint folder of one output folder."""

    def __init__(self, out_dir, key, settings):
        self.folder = Path(out_dir) / CHECKPOINT_DIR
        self.key = key
        self.settings = settings

    def open(self, *, force=False):
        """Create the folder or check that it belongs to this run; returns finished tiles."""
        run = self.folder / "run.json"
        if run.exists():
            try:
                old = json.loads(run.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                old = {}
            if old.get("key") != self.key:
                if not force:
                    raise CheckpointError(
                        f"{self.folder}: holds the checkpoints of a different run (another "
                        "capture or other settings); use --force to discard them")
                shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if not run.exists():
            atomic_write(run, json.dumps({"key": self.key, "settings": self.settings},
                                         indent=2) + "\n")
        return {int(p.stem.split("_")[1]) for p in self.folder.glob("tile_*.npz")}

    def path(self, index):
        return self.folder / f"tile_{index:05d}.npz"

    def save(self, index, arrays):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write(self.path(index), buf.getvalue(), force=True)

    def load(self, index, name):
        """One array of a finished tile (only that array is decompressed)."""
        with np.load(self.path(index)) as data:
            return data[name]

    def names(self, index):
        with np.load(self.path(index)) as data:
            return list(data.files)

    def remove(self):
        shutil.rmtree(self.folder, ignore_errors=True)
