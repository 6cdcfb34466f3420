"""Captures from a real rig (``microfit.capture/2``): a pinhole camera, point lights, exposures.

A ``/2`` manifest describes a flat target photographed by one calibrated perspective camera
under point lights at finite distance::

    {"format": "microfit.capture/2",
     "target": {"resolution": [W, H], "size": [sx, sy], "to_world": [[4 x 4]]},
     "camera": {"model": "pinhole", "width": w, "height": h,
                "fx": .., "fy": .., "cx": .., "cy": .., "to_world": [[4 x 4]]},
     "lights": [{"type": "point", "position": [x, y, z], "intensity": [r, g, b]}],
     "images": [{"file": "images/img_000.exr", "light": 0, "exposure": 1.0}, ...],
     "channels": ["R", "G", "B"], "saturation": 16.0,
     "normal_map": "normal.exr", "tangent_map": "tangent.exr"}

Conventions (the same base frame as ``microfit.capture/1``):

* **Target frame** (``target.to_world``: target -> world, a rigid 4 x 4, metres): origin at
  the target's centre, ``x`` towards increasing column, ``y`` towards row 0 (image up), ``z``
  the surface normal. Texel ``(row r, column c)`` of ``W x H`` texels over ``sx x sy`` metres
  has its centre at ``x = ((c + 1/2) / W - 1/2) sx``, ``y = (1/2 - (r + 1/2) / H) sy``.
  Directions handed to the solver are in the texel's frame: the target frame, or the one
  the optional normal/tangent maps (``W x H``, channels ``X Y Z``, target frame) give, as in
  ``/1``.
* **Camera frame** (``camera.to_world``: camera -> world): OpenCV's, ``x`` right, ``y`` down
  (towards increasing image row), ``z`` forward. A camera point ``(X, Y, Z)`` lands at pixel
  coordinates ``u = fx X / Z + cx``, ``v = fy Y / Z + cy`` (pixels; pixel ``(0, 0)``'s centre
  at ``(0, 0)``, ``u`` along columns, ``v`` along rows); optional OpenCV distortion
  ``k1, k2, p1, p2, k3`` applies to ``(X / Z, Y / Z)`` first.
* **Lights**: ``position`` in world metres, ``intensity`` in W/sr per channel (one number
  for all channels, or one per channel).
* **Pixels**: ``exposure x f(wi, wo) cos(theta_i) I / d^2`` at the surface point the pixel
  sees (``d`` the light-to-point distance, ``wi`` towards the light, ``wo`` towards the
  camera), linear. Images of one light at several exposures are merged: a reading at or
  above ``saturation`` (when given) or not finite is left out, the rest give
  ``sum(pixel) / sum(exposure)``.

Each texel centre is projected into every image and the image sampled there (bilinear; only
the image rows a band of texels projects onto are read). The BRDF sample handed to the
solver is ``merged / (cos(theta_i) I / d^2)``, with the texel's own ``wi``, ``wo``
(:class:`~microfit.maps.capture.RowBand` with per-texel geometry). Dropped and counted, per
sample (texel, light, channel) unless said: ``outside_image`` (the projection leaves the
image or lies behind the camera), ``grazing`` (the camera sees the texel less than
:data:`MIN_VIEW_ELEVATION_DEG` above its horizon), ``below_horizon`` (the light below it),
``bad_frame`` (no frame from the normal map), ``saturated`` and ``non_finite`` (per image
reading), ``no_reading`` (a sample all of whose readings were left out), ``non_positive``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .capture import (MAX_SIDE, RIG_FORMAT, CaptureError, RowBand, check_exr, is_number,
                      texel_frames)

__all__ = ["RIG_FORMAT", "Target", "Camera", "PointLight", "RigImage", "RigCapture",
           "TexelGeometry", "texel_geometry", "project", "read_rig_capture",
           "MIN_VIEW_ELEVATION_DEG"]

#: A texel seen by the camera less than this far above its horizon is dropped (grazing).
MIN_VIEW_ELEVATION_DEG = 5.0
_DISTORTION = ("k1", "k2", "p1", "p2", "k3")


class Target(NamedTuple):
    """The flat target: ``width`` x ``height`` texels over ``size`` metres, its pose."""

    width: int
    height: int
    size: tuple
    to_world: np.ndarray


class Camera(NamedTuple):
    """A pinhole camera (OpenCV intrinsics and distortion, camera -> world pose)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    to_world: np.ndarray
    distortion: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)


class PointLight(NamedTuple):
    """A point light: world position (metres), intensity per channel (W/sr)."""

    position: np.ndarray
    intensity: np.ndarray


class RigImage(NamedTuple):
    """One image: its file, the index of its light, its exposure."""

    file: Path
    light: int
    exposure: float


class TexelGeometry(NamedTuple):
    """Per texel ``T`` and light ``L``: ``wi``/``wo`` ``(T, L, 3)`` in the target frame,
    ``falloff`` ``I / d^2`` ``(T, L, C)``, pixel coordinates ``u``, ``v`` ``(T,)`` of the
    texel centre's projection and whether it lies in front of the camera, ``ahead (T,)``."""

    wi: np.ndarray
    wo: np.ndarray
    falloff: np.ndarray
    u: np.ndarray
    v: np.ndarray
    ahead: np.ndarray


def texel_centres(target, first, last):
    """World positions ``(T, 3)`` of the centres of texel rows ``first..last``, row-major."""
    rows, cols = np.mgrid[first:last + 1, 0:target.width]
    x = ((cols + 0.5) / target.width - 0.5) * target.size[0]
    y = (0.5 - (rows + 0.5) / target.height) * target.size[1]
    local = np.stack([x, y, np.zeros_like(x), np.ones_like(x)], -1).reshape(-1, 4)
    return (local @ target.to_world.T)[:, :3]


def project(camera, points):
    """Pixel coordinates ``(u, v)`` of world ``points (N, 3)`` and ``ahead`` (depth > 0)."""
    rot, centre = camera.to_world[:3, :3], camera.to_world[:3, 3]
    cam = (points - centre) @ rot  # rows: camera coordinates (rot^T (p - c))
    z = cam[:, 2]
    ahead = z > 0
    safe = np.where(ahead, z, 1.0)
    x, y = cam[:, 0] / safe, cam[:, 1] / safe
    k1, k2, p1, p2, k3 = camera.distortion
    if any(camera.distortion):
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    return camera.fx * x + camera.cx, camera.fy * y + camera.cy, ahead


def texel_geometry(target, camera, lights, first, last):
    """The :class:`TexelGeometry` of texel rows ``first..last`` under ``lights``."""
    p = texel_centres(target, first, last)
    to_target = target.to_world[:3, :3].T
    lpos = np.stack([lt.position for lt in lights])  # (L, 3)
    d = lpos[None] - p[:, None]  # (T, L, 3)
    dist2 = np.sum(d * d, -1)
    wi = (d / np.sqrt(dist2)[..., None]) @ to_target.T
    view = camera.to_world[:3, 3] - p
    wo = (view / np.linalg.norm(view, axis=-1, keepdims=True)) @ to_target.T
    wo = np.broadcast_to(wo[:, None], wi.shape)
    falloff = np.stack([lt.intensity for lt in lights])[None] / dist2[..., None]
    u, v, ahead = project(camera, p)
    return TexelGeometry(wi, wo, falloff, u, v, ahead)


def _bilinear(rows, u, v, first_row):
    """Samples ``(T, C)`` of image rows ``rows (R, w, C)`` (starting at ``first_row``) at
    pixel coordinates ``u``, ``v`` (all inside the image)."""
    u0 = np.clip(np.floor(u).astype(int), 0, rows.shape[1] - 2)
    v0 = np.clip(np.floor(v).astype(int) - first_row, 0, rows.shape[0] - 2)
    fu, fv = (u - u0)[:, None], (v - first_row - v0)[:, None]
    a, b = rows[v0, u0], rows[v0, u0 + 1]
    c, d = rows[v0 + 1, u0], rows[v0 + 1, u0 + 1]
    return (1 - fv) * ((1 - fu) * a + fu * b) + fv * ((1 - fu) * c + fu * d)


@dataclass
class RigCapture:
    """A ``microfit.capture/2`` capture (see the module notes); reads bands like ``/1``."""

    source: Path
    target: Target
    camera: Camera
    lights: tuple
    images: tuple
    channels: tuple
    saturation: float | None = None
    normal_map: Path | None = None
    tangent_map: Path | None = None

    @property
    def height(self):
        return self.target.height

    @property
    def width(self):
        return self.target.width

    @property
    def n_images(self):
        return len(self.images)

    @property
    def light_indices(self):
        """The lights images refer to, in order: one sample per texel and channel each."""
        return tuple(sorted({im.light for im in self.images}))

    def read_rows(self, first, last):
        """The samples of texel rows ``first..last`` (inclusive) as a ``RowBand``."""
        from ..io.exr import read_exr_rows

        used = self.light_indices
        geo = texel_geometry(self.target, self.camera, [self.lights[i] for i in used],
                             first, last)
        t, m, c = geo.wi.shape[0], len(used), len(self.channels)
        cam = self.camera
        inside = (geo.ahead & (geo.u >= 0) & (geo.u <= cam.width - 1) & (geo.v >= 0)
                  & (geo.v <= cam.height - 1))
        wi, wo, framed = geo.wi, geo.wo, np.ones(t, bool)
        normals, tangents = self._frame_rows(first, last)
        if normals is None and tangents is not None:
            normals = np.broadcast_to(np.float32([0.0, 0.0, 1.0]), tangents.shape)
        if normals is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                n, tg, b = texel_frames(normals.reshape(-1, 3),
                                   None if tangents is None else tangents.reshape(-1, 3))
            to_local = np.stack([tg, b, n], axis=1)
            framed = np.all(np.isfinite(to_local), axis=(1, 2))
            to_local = np.where(framed[:, None, None], to_local, np.eye(3))
            wi = np.einsum("tij,tmj->tmi", to_local, wi)
            wo = np.einsum("tij,tmj->tmi", to_local, wo)
        seen = inside & framed
        steep = wo[:, 0, 2] >= math.sin(math.radians(MIN_VIEW_ELEVATION_DEG))
        visible = seen & steep  # (T,)
        lit = visible[:, None] & (wi[..., 2] > 0)  # (T, M)
        total = np.zeros((t, m, c))
        exposure = np.zeros((t, m, c))
        saturated = non_finite = 0
        su, sv = np.where(visible, geo.u, 0.0), np.where(visible, geo.v, 0.0)
        if visible.any():
            lo = int(np.floor(sv[visible].min()))
            hi = min(int(np.floor(sv[visible].max())) + 1, cam.height - 1)
            lo = max(0, min(lo, hi - 1))
            for im in self.images:
                k = used.index(im.light)
                pix = _bilinear(read_exr_rows(im.file, self.channels, lo, hi), su, sv, lo)
                fine = np.isfinite(pix)
                ok = fine if self.saturation is None else fine & (pix < self.saturation)
                ok &= lit[:, k, None]
                non_finite += int((~fine & lit[:, k, None]).sum())
                saturated += int((fine & ~ok & lit[:, k, None]).sum())
                total[:, k] += np.where(ok, pix, 0.0)
                exposure[:, k] += np.where(ok, im.exposure, 0.0)
        read = exposure > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            merged = total / np.where(read, exposure, 1.0)
        cos_i = np.where(lit, wi[..., 2], 1.0)[..., None]
        keep = read & (merged > 0)
        y = np.where(keep, merged / (cos_i * geo.falloff), 0.0)
        lit_c = np.broadcast_to(lit[..., None], keep.shape)
        per = m * c
        dropped = {"outside_image": int((~inside).sum()) * per,
                   "bad_frame": int((inside & ~framed).sum()) * per,
                   "grazing": int((seen & ~steep).sum()) * per,
                   "below_horizon": int((visible[:, None] & ~lit).sum()) * c,
                   "saturated": saturated, "non_finite": non_finite,
                   "no_reading": int((lit_c & ~read).sum()),
                   "non_positive": int((read & ~keep).sum())}
        return RowBand(y.astype(np.float32), keep.astype(np.float32), wi, wo, dropped)

    def _frame_rows(self, first, last):
        from ..io.exr import read_exr_rows

        return tuple(None if p is None else read_exr_rows(p, ("X", "Y", "Z"), first, last)
                     for p in (self.normal_map, self.tangent_map))


# ---------------------------------------------------------------------- the manifest
def _get(doc, key, where):
    if not isinstance(doc, dict) or key not in doc:
        raise CaptureError(f"{where}: missing {key!r}")
    return doc[key]


def _shown(value):
    return repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."


def _positive_int(value, where, top=MAX_SIDE):
    if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= top:
        raise CaptureError(f"{where}: must be an integer in [1, {top}], got {_shown(value)}")
    return value


def _real(value, where, positive=False):
    if not is_number(value) or not math.isfinite(value) or (positive and value <= 0):
        kind = "a finite number > 0" if positive else "a finite number"
        raise CaptureError(f"{where}: must be {kind}, got {_shown(value)}")
    return float(value)


def _vector(value, n, where, positive=False):
    if not isinstance(value, list) or len(value) != n:
        raise CaptureError(f"{where}: must be a list of {n} numbers, got {_shown(value)}")
    return np.array([_real(x, f"{where}[{i}]", positive) for i, x in enumerate(value)])


def _pose(value, where):
    """A rigid 4 x 4 transform (rotation, translation, last row 0 0 0 1)."""
    if not isinstance(value, list) or len(value) != 4:
        raise CaptureError(f"{where}: must be a 4 x 4 matrix (4 rows), got {_shown(value)}")
    m = np.stack([_vector(row, 4, f"{where}[{i}]") for i, row in enumerate(value)])
    rot = m[:3, :3]
    if (not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9)
            or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-5)
            or np.linalg.det(rot) <= 0):
        raise CaptureError(f"{where}: must be a rigid transform (orthonormal right-handed "
                           "rotation, last row [0, 0, 0, 1])")
    return m


def read_rig_capture(path, doc):
    """A :class:`RigCapture` from the manifest ``doc`` read from ``path``.

    Raises :class:`~microfit.maps.capture.CaptureError` naming the file, the JSON path
    (``camera.fx``, ``images[3].light``) and the problem.
    """
    path = Path(path)
    channels = doc.get("channels", ["R", "G", "B"])
    if (not isinstance(channels, list) or not channels or len(channels) > 64
            or not all(isinstance(c, str) and c for c in channels)
            or len(set(channels)) != len(channels)):
        raise CaptureError(f"{path}: channels: must be a list of 1 to 64 distinct channel "
                           f"names, got {_shown(channels)}")
    tdoc = _get(doc, "target", f"{path}")
    res = _get(tdoc, "resolution", f"{path}: target")
    if not isinstance(res, list) or len(res) != 2:
        raise CaptureError(f"{path}: target.resolution: must be [W, H], got {_shown(res)}")
    w, h = (_positive_int(x, f"{path}: target.resolution[{i}]") for i, x in enumerate(res))
    size = _vector(_get(tdoc, "size", f"{path}: target"), 2, f"{path}: target.size", True)
    target = Target(w, h, tuple(size), _pose(_get(tdoc, "to_world", f"{path}: target"),
                                             f"{path}: target.to_world"))
    cdoc = _get(doc, "camera", f"{path}")
    if _get(cdoc, "model", f"{path}: camera") != "pinhole":
        raise CaptureError(f"{path}: camera.model: must be 'pinhole', got "
                           f"{_shown(cdoc['model'])}")
    cw, ch = (_positive_int(_get(cdoc, k, f"{path}: camera"), f"{path}: camera.{k}")
              for k in ("width", "height"))
    fx, fy = (_real(_get(cdoc, k, f"{path}: camera"), f"{path}: camera.{k}", True)
              for k in ("fx", "fy"))
    cx, cy = (_real(_get(cdoc, k, f"{path}: camera"), f"{path}: camera.{k}")
              for k in ("cx", "cy"))
    dist = tuple(_real(cdoc.get(k, 0.0), f"{path}: camera.{k}") for k in _DISTORTION)
    camera = Camera(cw, ch, fx, fy, cx, cy,
                    _pose(_get(cdoc, "to_world", f"{path}: camera"), f"{path}: camera.to_world"),
                    dist)
    ldoc = _get(doc, "lights", f"{path}")
    if not isinstance(ldoc, list) or not ldoc:
        raise CaptureError(f"{path}: lights: must be a non-empty list")
    lights = []
    for k, entry in enumerate(ldoc):
        where = f"{path}: lights[{k}]"
        if _get(entry, "type", where) != "point":
            raise CaptureError(f"{where}.type: must be 'point', got {_shown(entry['type'])}")
        pos = _vector(_get(entry, "position", where), 3, f"{where}.position")
        inten = _get(entry, "intensity", where)
        inten = (np.full(len(channels), _real(inten, f"{where}.intensity", True))
                 if is_number(inten) else
                 _vector(inten, len(channels), f"{where}.intensity", True))
        lights.append(PointLight(pos, inten))
    sat = doc.get("saturation")
    sat = None if sat is None else _real(sat, f"{path}: saturation", True)
    entries = _get(doc, "images", f"{path}")
    if not isinstance(entries, list) or not entries:
        raise CaptureError(f"{path}: images: must be a non-empty list")
    images = []
    for k, entry in enumerate(entries):
        what = f"images[{k}]"
        name = _get(entry, "file", f"{path}: {what}")
        if not isinstance(name, str) or not name:
            raise CaptureError(f"{path}: {what}.file: needs a file name")
        light = _get(entry, "light", f"{path}: {what}")
        if not isinstance(light, int) or isinstance(light, bool) or not (
                0 <= light < len(lights)):
            raise CaptureError(f"{path}: {what}.light: must be a light index in [0, "
                               f"{len(lights) - 1}], got {_shown(light)}")
        exposure = _real(entry.get("exposure", 1.0), f"{path}: {what}.exposure", True)
        file = path.parent / name
        check_exr(path, file, channels, what, cw, ch)
        images.append(RigImage(file, light, exposure))
    maps = {}
    for key in ("normal_map", "tangent_map"):
        name = doc.get(key)
        if name is not None:
            if not isinstance(name, str) or not name:
                raise CaptureError(f"{path}: {key}: must be a file name, got {_shown(name)}")
            check_exr(path, path.parent / name, ("X", "Y", "Z"), key, w, h)
            name = path.parent / name
        maps[key] = name
    return RigCapture(path, target, camera, tuple(lights), tuple(images), tuple(channels),
                      sat, maps["normal_map"], maps["tangent_map"])
