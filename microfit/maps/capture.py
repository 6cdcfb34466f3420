"""Captures: a stack of linear images plus the light and view direction of each.

A capture on disk is a JSON manifest (``"format": "microfit.capture/1"``, written e.g. by
``data-synth capture``) naming one linear EXR image per light/view pair::

    {"format": "microfit.capture/1", "width": 512, "height": 512, "channels": ["R", "G", "B"],
     "images": [{"file": "images/img_000.exr", "light": [x, y, z], "view": [x, y, z],
                 "irradiance": 1.0}, ...],
     "normal_map": "normal.exr", "tangent_map": "tangent.exr"}

A pixel holds the reflected radiance ``f(wi, wo) cos(theta_i) E`` of a directional light of
irradiance ``E`` (at normal incidence) seen by an orthographic camera; ``light`` and ``view``
point away from the surface in the sample's base frame (``z`` its normal, ``x`` towards
increasing column, ``y`` towards row 0: image up, the same frame as ``microfit.capture/2``,
:mod:`microfit.maps.rig`, whose rig captures this module's :func:`read_capture` opens as well).
Optional normal and tangent maps (channels ``X``, ``Y``, ``Z``, base frame) give each texel
its own local frame (the tangent is made orthogonal to the normal; without a tangent map the
base ``x`` axis projected onto the tangent plane). The same capture held in memory (or in an ``.npz``
with arrays ``pixels (M, H, W, C)``, ``lights (M, 3)``, ``views (M, 3)``, optional
``irradiance (M,)``, ``normals (H, W, 3)``, ``tangents (H, W, 3)``) serves the Python API.

Rows are read in bands (:meth:`Capture.read_rows`): the capture is never held whole. Every
error names the file and what is wrong. Non-finite and non-positive pixels, and light/view
pairs below a texel's horizon (whatever their pixel), are dropped per sample and counted,
as are the samples of a texel whose normal map entry is zero or not finite (no frame).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["CaptureError", "Capture", "ImageSpec", "RowBand", "read_capture", "CAPTURE_FORMAT"]

CAPTURE_FORMAT = "microfit.capture/1"
#: A rig's capture (camera, point lights, exposures): read by :mod:`microfit.maps.rig`.
RIG_FORMAT = "microfit.capture/2"
CAPTURE_FORMATS = (CAPTURE_FORMAT, RIG_FORMAT)


class CaptureError(ValueError):
    """A capture that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class ImageSpec:
    """One image of a capture: its file (None in memory), directions and irradiance."""

    file: Path | None
    light: np.ndarray
    view: np.ndarray
    irradiance: float


class RowBand(NamedTuple):
    """The samples of a band of rows, texels row-major.

    ``y`` BRDF values ``(T, M, C)`` (1/sr; dropped samples hold 0), ``weight`` ``(T, M, C)``
    (1 kept, 0 dropped), ``wi``/``wo`` local directions, ``(M, 3)`` when every texel shares
    the base frame or ``(T, M, 3)``; ``dropped`` counts of dropped samples by reason.
    """

    y: np.ndarray
    weight: np.ndarray
    wi: np.ndarray
    wo: np.ndarray
    dropped: dict


@dataclass
class Capture:
    """A capture: size, channels, images, optional frame maps (see the module notes)."""

    source: Path | None
    height: int
    width: int
    channels: tuple
    images: tuple
    normal_map: Path | None = None
    tangent_map: Path | None = None
    arrays: dict = field(default_factory=dict, repr=False)

    @property
    def n_images(self):
        return len(self.images)

    @classmethod
    def from_arrays(cls, pixels, lights, views, irradiance=None, normals=None, tangents=None,
                    channels=None, source=None):
        """A capture held in memory: ``pixels (M, H, W, C)``, ``lights``/``views (M, 3)``."""
        where = f"{source}: " if source else ""
        pixels = np.asarray(pixels, np.float32)
        if pixels.ndim != 4 or 0 in pixels.shape:
            raise CaptureError(f"{where}pixels must have shape (images, height, width, "
                               f"channels), each at least 1, got {pixels.shape}")
        m, h, w, c = pixels.shape
        lights, views = np.asarray(lights, float), np.asarray(views, float)
        for name, arr in (("lights", lights), ("views", views)):
            if arr.shape != (m, 3):
                raise CaptureError(f"{where}{name} must have shape ({m}, 3), got {arr.shape}")
        irr = np.ones(m) if irradiance is None else np.asarray(irradiance, float)
        if irr.shape != (m,):
            raise CaptureError(f"{where}irradiance must have shape ({m},), got {irr.shape}")
        images = tuple(
            ImageSpec(None, _direction(lights[k], f"{where}image {k}", "light"),
                      _direction(views[k], f"{where}image {k}", "view"),
                      _irradiance(irr[k], f"{where}image {k}"))
            for k in range(m))
        arrays = {"pixels": pixels}
        for name, arr in (("normals", normals), ("tangents", tangents)):
            if arr is not None:
                arr = np.asarray(arr, np.float32)
                if arr.shape != (h, w, 3):
                    raise CaptureError(f"{where}{name} must have shape ({h}, {w}, 3), "
                                       f"got {arr.shape}")
                arrays[name] = arr
        chans = tuple(channels) if channels else tuple("RGB"[:c]) if c <= 3 else tuple(
            f"C{i}" for i in range(c))
        return cls(source, h, w, chans, images, arrays=arrays)

    # ------------------------------------------------------------------ reading rows
    def _pixels(self, first, last):
        """Pixels ``(M, rows, W, C)`` of rows ``first..last`` (inclusive)."""
        if "pixels" in self.arrays:
            return self.arrays["pixels"][:, first:last + 1]
        from ..io.exr import read_exr_rows

        return np.stack([read_exr_rows(im.file, self.channels, first, last)
                         for im in self.images])

    def _frame_rows(self, first, last):
        """Normals and tangents ``(rows, W, 3)`` of the band, or ``(None, None)``."""
        from ..io.exr import read_exr_rows

        def rows(key, path):
            if key in self.arrays:
                return self.arrays[key][first:last + 1]
            if path is not None:
                return read_exr_rows(path, ("X", "Y", "Z"), first, last)
            return None

        return rows("normals", self.normal_map), rows("tangents", self.tangent_map)

    def read_rows(self, first, last):
        """The samples of rows ``first..last`` (inclusive) as a :class:`RowBand`."""
        pix = self._pixels(first, last)  # (M, R, W, C)
        m, r, w, c = pix.shape
        pix = pix.reshape(m, r * w, c).transpose(1, 0, 2)  # (T, M, C)
        lights = np.stack([im.light for im in self.images])
        views = np.stack([im.view for im in self.images])
        irr = np.array([im.irradiance for im in self.images])
        normals, tangents = self._frame_rows(first, last)
        if normals is None and tangents is not None:
            # A tangent map alone still turns every texel's frame about the base normal.
            normals = np.broadcast_to(np.asarray([0.0, 0.0, 1.0], np.float32), tangents.shape)
        if normals is None:
            wi, wo = lights, views
            cos_i = np.broadcast_to(lights[:, 2], (r * w, m))
            above = framed = np.ones((r * w, m), bool)
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                n, t, b = texel_frames(normals.reshape(-1, 3),
                                  None if tangents is None else tangents.reshape(-1, 3))
            to_local = np.stack([t, b, n], axis=1)  # (T, 3, 3): rows = local axes
            # A zero or non-finite normal (or a tangent along it) gives no frame.
            ok = np.all(np.isfinite(to_local), axis=(1, 2))
            to_local = np.where(ok[:, None, None], to_local, np.eye(3))
            framed = np.broadcast_to(ok[:, None], (r * w, m))
            wi = np.einsum("tij,mj->tmi", to_local, lights)
            wo = np.einsum("tij,mj->tmi", to_local, views)
            above = (wi[..., 2] > 0) & (wo[..., 2] > 0) & framed
            cos_i = np.where(above, wi[..., 2], 1.0)
        finite = np.isfinite(pix)
        positive = finite & (pix > 0)
        seen = np.broadcast_to(above[:, :, None], pix.shape)
        keep = positive & seen
        with np.errstate(invalid="ignore", divide="ignore"):
            y = np.where(keep, pix / (irr[None, :, None] * cos_i[:, :, None]), 0.0)
        # A pair below the texel's horizon counts as such whatever its pixel holds (a
        # renderer or a camera writes 0 there); the pixel tests apply to the others.
        unframed = ~np.broadcast_to(framed[:, :, None], pix.shape)
        dropped = {"non_finite": int((~finite & seen).sum()),
                   "non_positive": int((finite & ~positive & seen).sum()),
                   "below_horizon": int((~seen & ~unframed).sum()),
                   "bad_frame": int(unframed.sum())}
        return RowBand(y.astype(np.float32), keep.astype(np.float32), wi, wo, dropped)


def texel_frames(normals, tangents):
    """Orthonormal ``(n, t, b)`` per texel from a normal (and optional tangent) map."""
    n = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    t = np.broadcast_to([1.0, 0.0, 0.0], n.shape) if tangents is None else tangents
    t = t - np.sum(t * n, axis=-1, keepdims=True) * n
    t = t / np.linalg.norm(t, axis=-1, keepdims=True)
    return n, t, np.cross(n, t)


def is_number(value):
    """Whether ``value`` is a JSON number (not a bool) or a NumPy real scalar."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))




def _direction(vec, where, what):
    if isinstance(vec, np.ndarray):
        ok = vec.shape == (3,) and vec.dtype.kind in "iuf"
    else:
        ok = isinstance(vec, (list, tuple)) and len(vec) == 3 and all(map(is_number, vec))
    v = np.asarray(vec, float) if ok else None
    if v is None or not np.all(np.isfinite(v)):
        shown = repr(vec) if len(repr(vec)) <= 80 else repr(vec)[:77] + "..."
        raise CaptureError(f"{where}: {what} direction must be 3 finite numbers, got {shown}")
    norm = np.linalg.norm(v)
    if norm == 0:
        raise CaptureError(f"{where}: {what} direction is the zero vector")
    v = v / norm
    if v[2] <= 0:
        shown = [round(float(x), 4) for x in v]
        raise CaptureError(f"{where}: {what} direction {shown} is at or below the horizon "
                           "(z <= 0)")
    return v


def _irradiance(value, where):
    if not is_number(value):
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise CaptureError(f"{where}: irradiance must be a number, got {shown}")
    e = float(value)
    if not (np.isfinite(e) and e > 0):
        raise CaptureError(f"{where}: irradiance must be finite and > 0, got {value!r}")
    return e


#: A manifest larger than this is not one (a 4096-image manifest is about 1 MB).
MANIFEST_MAX_BYTES = 64 << 20
#: Captures larger than this many texels on a side are refused before anything is read.
MAX_SIDE = 1 << 16


def _not_regular(path):
    """Why ``path`` is no regular file to read (links followed), or None."""
    import os
    import stat

    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "not found"
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if stat.S_ISREG(mode):
        return None
    kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else (
        "a device or socket")
    return f"is {kind}, not a regular file"


def _read_npz(path):
    """The arrays of an ``.npz`` capture, checked for kind, shape and dtype (no pickle)."""
    import zipfile

    if not zipfile.is_zipfile(path):
        raise CaptureError(f"{path}: not an .npz archive (no zip directory)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise CaptureError(f"{path}: not a readable .npz file ({exc})") from None
    missing = [k for k in ("pixels", "lights", "views") if k not in arrays]
    if missing:
        raise CaptureError(f"{path}: missing array(s) {', '.join(missing)}")
    for key, arr in arrays.items():
        if key in ("pixels", "lights", "views", "irradiance", "normals", "tangents") and (
                arr.dtype.kind not in "iuf"):
            raise CaptureError(f"{path}: array {key!r} must hold real numbers, got dtype "
                               f"{arr.dtype}")
    pixels = arrays["pixels"]
    if pixels.ndim != 4 or 0 in pixels.shape:
        raise CaptureError(f"{path}: 'pixels' must have shape (images, height, width, "
                           f"channels), each at least 1, got {pixels.shape}")
    return arrays


def _manifest(path):
    """The manifest document (a dict), read with a size cap and no recursion limit hit."""
    import os

    size = os.stat(path).st_size
    if size > MANIFEST_MAX_BYTES:
        raise CaptureError(f"{path}: {size} bytes, more than a capture manifest "
                           f"({MANIFEST_MAX_BYTES})")
    try:
        with open(path, "rb") as f:
            raw = f.read(MANIFEST_MAX_BYTES + 1)
        doc = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise CaptureError(f"{path}: not a UTF-8 JSON manifest") from None
    except json.JSONDecodeError as exc:
        raise CaptureError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno}, column "
                           f"{exc.colno})") from None
    except RecursionError:
        raise CaptureError(f"{path}: not a capture manifest (JSON nested too deeply)") from None
    except OSError as exc:
        raise CaptureError(f"{path}: cannot be read ({exc.strerror})") from None
    if not isinstance(doc, dict) or doc.get("format") not in CAPTURE_FORMATS:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        shown = repr(got) if len(repr(got)) <= 80 else repr(got)[:77] + "..."
        raise CaptureError(f"{path}: not a capture manifest (format {shown}, expected "
                           f"{CAPTURE_FORMAT!r} or {RIG_FORMAT!r})")
    return doc


def check_exr(manifest, file, names, what, width, height):
    """Check that the image ``file`` named at ``what`` of ``manifest`` is a readable EXR of
    ``width x height`` pixels holding the channels ``names``; else a :class:`CaptureError`."""
    from ..io.exr import ExrError, exr_info

    why = _not_regular(file)
    if why is not None:
        raise CaptureError(f"{manifest}: {what}: {file}: image file {why}")
    try:
        h, w, have, _ = exr_info(file)
    except ExrError as exc:
        raise CaptureError(f"{manifest}: {what}: {exc}") from None
    if (h, w) != (height, width):
        raise CaptureError(f"{manifest}: {what} {file} is {w} x {h}, the manifest says "
                           f"{width} x {height}")
    lacking = [c for c in names if c not in have]
    if lacking:
        raise CaptureError(f"{manifest}: {what} {file} lacks channel(s) {', '.join(lacking)} "
                           f"(has {', '.join(have)})")


def read_capture(path):
    """Open a capture: a ``microfit.capture/1`` JSON manifest or an ``.npz`` array form,
    or a rig's ``microfit.capture/2`` manifest (a :class:`microfit.maps.rig.RigCapture`).

    Only headers are read here (sizes, channels); pixels are read by bands of rows later.
    Raises :class:`CaptureError` naming the file, the JSON path (``images[3].light``) and the
    problem: a missing or special (FIFO, device) file, a wrong type or range, deep nesting, a
    size or channel mismatch, a direction below the horizon, an NPZ that is no archive or
    holds no images or channels.
    """
    path = Path(path)
    why = _not_regular(path)
    if why is not None:
        raise CaptureError(f"{path}: capture manifest {why}")
    if path.suffix == ".npz":
        arrays = _read_npz(path)
        return Capture.from_arrays(arrays["pixels"], arrays["lights"], arrays["views"],
                                   arrays.get("irradiance"), arrays.get("normals"),
                                   arrays.get("tangents"), source=path)
    doc = _manifest(path)
    if doc["format"] == RIG_FORMAT:
        from .rig import read_rig_capture

        return read_rig_capture(path, doc)
    size = {}
    for key in ("width", "height"):
        val = doc.get(key)
        if not isinstance(val, int) or isinstance(val, bool) or not 1 <= val <= MAX_SIDE:
            raise CaptureError(f"{path}: {key} must be an integer in [1, {MAX_SIDE}], got "
                               f"{val!r}"[:200])
        size[key] = val
    channels = doc.get("channels", ["R", "G", "B"])
    if (not isinstance(channels, list) or not channels or len(channels) > 64
            or not all(isinstance(c, str) and c for c in channels)
            or len(set(channels)) != len(channels)):
        raise CaptureError(f"{path}: channels must be a list of 1 to 64 distinct channel "
                           f"names, got {channels!r}"[:300])
    entries = doc.get("images")
    if not isinstance(entries, list) or not entries:
        raise CaptureError(f"{path}: images must be a non-empty list")
    images = []
    for k, entry in enumerate(entries):
        what = f"images[{k}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or (
                not entry["file"]):
            raise CaptureError(f"{path}: {what}.file: needs a file name")
        file = path.parent / entry["file"]
        where = f"{path}: {what} ({entry['file']})"
        for key in ("light", "view"):
            if key not in entry:
                raise CaptureError(f"{where}: missing {key!r} direction")
        light = _direction(entry["light"], f"{path}: {what}.light", "light")
        view = _direction(entry["view"], f"{path}: {what}.view", "view")
        irr = _irradiance(entry.get("irradiance", 1.0), f"{path}: {what}.irradiance")
        check_exr(path, file, channels, what, size["width"], size["height"])
        images.append(ImageSpec(file, light, view, irr))
    maps = {}
    for key in ("normal_map", "tangent_map"):
        name = doc.get(key)
        if name is None:
            maps[key] = None
            continue
        if not isinstance(name, str) or not name:
            raise CaptureError(f"{path}: {key} must be a file name, got {name!r}"[:200])
        check_exr(path, path.parent / name, ("X", "Y", "Z"), key, size["width"],
                  size["height"])
        maps[key] = path.parent / name
    return Capture(path, size["height"], size["width"], tuple(channels), tuple(images),
                   normal_map=maps["normal_map"], tangent_map=maps["tangent_map"])
