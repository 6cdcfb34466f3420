"""The capture's per-texel shading frames behind a maps export (its normal and tangent maps).

:func:`read_frames` finds the capture a ``maps.json`` names and reads its frames
(:func:`microfit.maps.capture.texel_frames`); :func:`frame_angle` lifts a direction stored in
the quad's tangent plane back onto a texel's own frame (what a viewer does with the normal
map). Used by :mod:`microfit.export.gltf_maps` (the notes on frames there).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .base import MapsExportError

__all__ = ["TexelFrames", "frame_angle", "read_frames"]


class TexelFrames(NamedTuple):
    """Per-texel shading frames of the capture the maps were fitted from, in its base frame
    (``x`` along increasing columns, ``y`` towards row 0, ``z`` the sample's normal), by the
    rule of :func:`microfit.maps.capture.texel_frames`; ``(H * W, 3)`` each.

    Attributes
    ----------
    normal, tangent, bitangent : ndarray
    source : str
        The normal (and tangent) map files.
    """

    normal: np.ndarray
    tangent: np.ndarray
    bitangent: np.ndarray
    source: str


def _capture_path(doc, manifest_path, capture):
    if capture is not None:
        return Path(capture)
    source = doc.get("source") if isinstance(doc.get("source"), dict) else {}
    name = source.get("capture")
    if not isinstance(name, str) or not name.endswith(".json"):
        return None
    for cand in (Path(name), manifest_path.parent / name,
                 manifest_path.parent / Path(name).name):
        if cand.is_file():
            return cand
    return None


def read_frames(doc, manifest_path, height, width, capture=None):
    """``(frames, note)``: the per-texel :class:`TexelFrames` of the capture behind a maps
    manifest, or ``None`` where the capture has no normal map (a tangent map without a
    normal map is not used by the fit either), is not found (an arrays/NPZ capture, a moved
    folder; ``note`` empty) or cannot be read (``note`` says why).

    Raises
    ------
    MapsExportError
        The capture's frame maps are of another size than the maps, or hold a texel without
        a frame (a zero or non-finite normal).
    """
    from ..maps.capture import CaptureError, read_capture, texel_frames
    from ..io.exr import ExrError, read_exr_rows

    path = _capture_path(doc, manifest_path, capture)
    if path is None:
        return None, ""
    try:
        cap = read_capture(path)
        if cap.normal_map is None:
            return None, ""
        normals = read_exr_rows(cap.normal_map, ("X", "Y", "Z"), 0, cap.height - 1)
        tangents = None if cap.tangent_map is None else read_exr_rows(
            cap.tangent_map, ("X", "Y", "Z"), 0, cap.height - 1)
    except (CaptureError, ExrError, OSError) as exc:
        return None, f"the capture's frames were not read ({exc}): exported flat"
    if (cap.height, cap.width) != (height, width):
        raise MapsExportError(f"{path}: {cap.height} x {cap.width} pixels, "
                              f"{manifest_path} says {height} x {width}")
    with np.errstate(invalid="ignore", divide="ignore"):
        n, t, b = texel_frames(np.asarray(normals, np.float64).reshape(-1, 3),
                               None if tangents is None else
                               np.asarray(tangents, np.float64).reshape(-1, 3))
    bad = ~np.all(np.isfinite(np.concatenate([n, t, b], axis=1)), axis=1) | (n[:, 2] <= 0)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MapsExportError(f"{cap.normal_map}: texel at row {i // width}, column "
                              f"{i % width} has no frame (normal zero, not finite, facing away, "
                              "or along its tangent)")
    names = ", ".join(str(m) for m in (cap.normal_map, cap.tangent_map) if m is not None)
    return TexelFrames(n, t, b, names), ""


def frame_angle(angle, frames):
    """The rotation from the texel's tangent of the tangent-plane direction whose in-plane
    (base ``x``, ``y``) angle is ``angle``: the direction lifted along ``z`` onto the
    texel's tangent plane (the inverse of the projection
    :func:`microfit.export.gltf_maps_material.material` stores)."""
    n = frames.normal
    v = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=-1)
    v[:, 2] = -(v[:, 0] * n[:, 0] + v[:, 1] * n[:, 1]) / n[:, 2]
    return np.arctan2(np.sum(v * frames.bitangent, axis=-1), np.sum(v * frames.tangent, axis=-1))
