"""Tiles of a capture and their checkpoints: what makes a map fit bounded and resumable.

A tile is a band of ``rows`` image rows (the last one shorter); its texels are padded to a
fixed lane count so every tile runs the same compiled program. A finished tile is saved as
``<out>/.fit-maps/tile_<index>.npz`` (atomically); ``run.json`` beside the tiles records the
run's identity: a digest of the content of every input that matters (the manifest's bytes,
every image's and frame map's bytes, or an array capture's arrays) and of the options. A run
adopts a checkpoint folder only when its ``run.json`` holds the same identity; a folder
without ``run.json``, with another identity, or with a tile that is not one of this run's
(truncated, misshapen, of another size) is refused with one line, and ``--force`` discards
it (a damaged tile alone is discarded and fitted again). Tiles are fitted independently and
deterministically, so a resumed run gives the same bytes as one that was never interrupted.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write

__all__ = ["Tile", "plan_tiles", "Checkpoint", "CheckpointError", "CHECKPOINT_DIR",
           "TileLayout", "RUN_FORMAT"]

CHECKPOINT_DIR = ".fit-maps"
RUN_FORMAT = "microfit.maps-run/1"
#: ``run.json`` larger than this is not ours.
_RUN_MAX_BYTES = 1 << 20
_TILE_NAME = re.compile(r"tile_(\d{5})\.npz")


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


@dataclass(frozen=True)
class TileLayout:
    """What a tile of this run holds: array name -> trailing shape (after the texel axis)."""

    arrays: dict

    def check(self, path, tile, width):
        """Raise :class:`CheckpointError` unless the ``.npz`` at ``path`` is a whole tile of
        this run (every array present, float, ``(texels, *trailing)``, finite counts)."""
        n = tile.n_texels(width)
        try:
            if not zipfile.is_zipfile(path):
                raise ValueError("not an .npz archive")
            with np.load(path, allow_pickle=False) as data:
                for name, trailing in self.arrays.items():
                    if name not in data.files:
                        raise ValueError(f"lacks {name!r}")
                    arr = data[name]
                    if arr.dtype.kind not in "fiu" or arr.shape != (n, *trailing):
                        raise ValueError(f"{name!r} is {arr.dtype} {arr.shape}, expected "
                                         f"({n}, {', '.join(map(str, trailing))})")
                for name in data.files:
                    if name.startswith("dropped."):
                        arr = data[name]
                        if arr.shape != () or arr.dtype.kind not in "iu" or int(arr) < 0:
                            raise ValueError(f"{name!r} is not a count")
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            raise CheckpointError(f"{path}: not a whole checkpoint tile of this run ({exc})"
                                  "; use --force to fit it again") from None


def run_identity(settings, digests):
    """The identity of a run: SHA-256 of its options and of its inputs' content digests."""
    h = hashlib.sha256(json.dumps({"settings": settings, "inputs": digests},
                                  sort_keys=True).encode())
    return h.hexdigest()


class Checkpoint:
    """The checkpoint folder of one output folder."""

    def __init__(self, out_dir, key, settings):
        self.folder = Path(out_dir) / CHECKPOINT_DIR
        self.key = key
        self.settings = settings

    def _stored_key(self):
        """The identity in ``run.json``, or None when it is absent or not ours."""
        run = self.folder / "run.json"
        try:
            if not run.is_file() or run.stat().st_size > _RUN_MAX_BYTES:
                return None
            old = json.loads(run.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            return None
        if not isinstance(old, dict) or old.get("format") != RUN_FORMAT:
            return None
        key = old.get("key")
        return key if isinstance(key, str) else None

    def open(self, tiles, width, layout, *, force=False):
        """Create the folder or adopt it when it is this run's; returns the finished tiles.

        Raises :class:`CheckpointError` for a folder of another run, one without an
        identity, or a damaged tile (``force``: discard the folder, or the damaged tiles
        only when the identity matches).
        """
        if os.path.lexists(self.folder) and not self.folder.is_dir():
            raise CheckpointError(f"{self.folder}: is not a folder")
        if self.folder.is_dir():
            stored = self._stored_key()
            if stored != self.key:
                if not force:
                    what = ("holds the checkpoints of a different run (another capture, "
                            "other image content or other settings)" if stored else
                            "holds checkpoints without this run's identity (no valid run.json)")
                    raise CheckpointError(f"{self.folder}: {what}; use --force to discard "
                                          "them")
                shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        if self._stored_key() != self.key:
            atomic_write(self.folder / "run.json",
                         json.dumps({"format": RUN_FORMAT, "key": self.key,
                                     "settings": self.settings}, indent=2) + "\n", force=True)
        by_index = {t.index: t for t in tiles}
        done = set()
        for path in sorted(self.folder.iterdir()):
            match = _TILE_NAME.fullmatch(path.name)
            if not match:
                continue
            try:
                tile = by_index.get(int(match.group(1)))
                if tile is None:
                    raise CheckpointError(f"{path}: not a tile of this run's plan; use "
                                          "--force to discard it")
                layout.check(path, tile, width)
            except CheckpointError:
                if not force:
                    raise
                path.unlink()
                continue
            done.add(tile.index)
        return done

    def path(self, index):
        return self.folder / f"tile_{index:05d}.npz"

    def save(self, index, arrays):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write(self.path(index), buf.getvalue(), force=True)

    def load(self, index, name):
        """One array of a finished tile (only that array is decompressed)."""
        with np.load(self.path(index), allow_pickle=False) as data:
            return data[name]

    def names(self, index):
        with np.load(self.path(index), allow_pickle=False) as data:
            return list(data.files)

    def remove(self):
        shutil.rmtree(self.folder, ignore_errors=True)
