"""8-bit textures for glTF: quantisation, the sRGB transfer curve, and a minimal PNG encoder.

glTF 2.0 stores colour textures (``baseColorTexture``, ``KHR_materials_specular``'s
``specularColorTexture``) sRGB-encoded and every other texture (``metallicRoughnessTexture``,
``anisotropyTexture``) linear. A value ``x`` in [0, 1] is stored as the byte
``round(255 x)`` and read back as ``byte / 255``; :func:`quantise` and :func:`dequantise`
are that pair, so the values a viewer sees are ``dequantise(quantise(x))`` exactly (PNG is
lossless).

References
----------
IEC 61966-2-1:1999, "Default RGB colour space - sRGB" (the piecewise transfer curve).
W3C, "Portable Network Graphics (PNG) Specification (Third Edition)", 2025: signature,
``IHDR``/``IDAT``/``IEND`` chunks with CRC-32, zlib stream, filter type 2 ("Up").
Khronos, glTF 2.0 specification, section 3.9 "Materials" (texture encodings).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["srgb_encode", "srgb_decode", "quantise", "dequantise", "encode_png"]

#: PNG colour types by channel count: grey, grey + alpha, RGB, RGBA.
_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}
_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def srgb_encode(x):
    """Linear values in [0, 1] to the sRGB-encoded ones (IEC 61966-2-1); clipped to [0, 1]."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def srgb_decode(v):
    """Inverse of :func:`srgb_encode`: sRGB-encoded values in [0, 1] to linear ones."""
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, np.power((v + 0.055) / 1.055, 2.4))


def quantise(x):
    """Values in [0, 1] (clipped) to bytes: ``round(255 x)``, ``uint8``."""
    return np.rint(np.clip(np.asarray(x, np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def dequantise(q):
    """Bytes to the values a reader sees: ``q / 255`` (float64)."""
    return np.asarray(q, np.float64) / 255.0


def _chunk(kind, data):
    body = kind + data
    return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))


def encode_png(pixels) -> bytes:
    """A PNG file of ``pixels``: ``uint8`` of shape ``(H, W)`` or ``(H, W, C)``, ``C`` in 1..4.

    Row 0 is the top row of the image (PNG's, and glTF's texture origin). Every scanline
    uses filter type 2 ("Up", the byte difference to the row above), which suits smooth
    parameter maps; non-interlaced, 8 bits per channel.
    """
    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in _COLOUR_TYPE:
        raise ValueError(f"encode_png: need uint8 (H, W[, 1..4]), got {pixels.dtype} "
                         f"{pixels.shape}")
    height, width, nc = pixels.shape
    if height == 0 or width == 0:
        raise ValueError(f"encode_png: empty image {pixels.shape}")
    rows = pixels.reshape(height, width * nc)
    up = np.empty_like(rows)
    up[0] = rows[0]
    up[1:] = rows[1:] - rows[:-1]  # uint8 arithmetic wraps modulo 256, as PNG's filter does
    raw = np.concatenate([np.full((height, 1), 2, np.uint8), up], axis=1)
    header = struct.pack(">IIBBBBB", width, height, 8, _COLOUR_TYPE[nc], 0, 0, 0)
    return (_SIGNATURE + _chunk(b"IHDR", header)
            + _chunk(b"IDAT", zlib.compress(raw.tobytes(), 9)) + _chunk(b"IEND", b""))
