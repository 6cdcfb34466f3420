"""A preview people look at: a sphere shaded with microfit's own model.

Orthographic view from +z of the unit sphere of :mod:`microfit.export.mesh` (same tangent
frame as every export: tangent ``dp/dphi``, bitangent ``n x t``, so ``rotation`` turns the
anisotropy counter-clockwise on screen). Lighting: a directional light of irradiance ``E``
(``light`` direction, world) plus an environment, constant radiance ``L_env`` or a
latitude-longitude EXR (y up). Pixel radiance
``f(wi_light, wo) cos(theta_light) E + integral f cos L_env``; the integral is estimated with
``samples`` directions per pixel, half from the model's visible-normal sampler and half
cosine-weighted, combined with the balance heuristic (Veach 1997, sec. 9.2), fixed seed.

For a fit with its table, :func:`measured_panel` shades each pixel's directional-light term
with the nearest measured direction pair instead of the model, for a side-by-side view.

A PNG shows the radiance through :func:`tone_map`: scaled by the exposure (by default
:func:`auto_exposure`, the log-average luminance to mid grey; ``microfit preview --exposure``
sets it), Reinhard's extended curve on the luminance (hue kept), then the sRGB encoding
(:func:`srgb_encode`). An EXR keeps the linear radiance, unscaled.

References
----------
E. Reinhard, M. Stark, P. Shirley, J. Ferwerda, "Photographic Tone Reproduction for Digital
Images", SIGGRAPH 2002.
E. Veach, "Robust Monte Carlo Methods for Light Transport Simulation", PhD thesis, 1997.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .mesh import frame_at

__all__ = ["Label", "Preview", "auto_exposure", "measured_panel", "render", "render_model",
           "srgb_encode", "tangent_overlay", "to_png_bytes", "tone_map"]

DEFAULT_LIGHT = (-0.45, 0.55, 0.7)


class Preview(NamedTuple):
    """A rendered sphere: linear RGB radiance (H, W, 3), the sphere mask, the local frames."""

    image: np.ndarray
    mask: np.ndarray
    wi_light: np.ndarray  # (M, 3) local light direction of each sphere pixel
    wo: np.ndarray  # (M, 3) local view direction
    rotation: float


def _pixels(size):
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    r2 = x * x + y * y
    mask = r2 < 1.0
    n = np.stack([x[mask], y[mask], np.sqrt(1.0 - r2[mask])], -1)
    theta = np.arccos(np.clip(n[:, 1], -1.0, 1.0))
    phi = np.arctan2(n[:, 0], n[:, 2])
    _, t, b = frame_at(theta, phi)
    return mask, n, t, b


def _local(w, t, b, n):
    return np.stack([np.sum(w * t, -1), np.sum(w * b, -1), np.sum(w * n, -1)], -1)


def _env_lookup(env, w):
    """Radiance of a latitude-longitude map (H, W, 3), y up, at world directions ``w``."""
    h, wdt = env.shape[:2]
    u = (np.arctan2(w[:, 0], -w[:, 2]) / (2 * math.pi) + 0.5) % 1.0
    v = np.arccos(np.clip(w[:, 1], -1.0, 1.0)) / math.pi
    return env[np.minimum((v * h).astype(int), h - 1), np.minimum((u * wdt).astype(int), wdt - 1)]


def render(fit, size=256, **options) -> Preview:
    """Render the sphere with the fitted model (:func:`render_model` of ``fit``'s model)."""
    return render_model(fit.model, fit.model_params(), size, **options)


def render_model(model, params, size=256, *, light=DEFAULT_LIGHT, irradiance=3.0,
                 environment=0.2, samples=32, seed=0) -> Preview:
    """Render the sphere with ``model`` at ``params``.

    Parameters
    ----------
    model : microfit.Model
    params : dict
        Its parameter pytree.
    size : int
        Image width and height in pixels.
    light : 3-tuple
        Direction towards the directional light (world; normalised here).
    irradiance : float
        Its irradiance ``E`` (normal incidence).
    environment : float or ndarray (H, W, 3)
        Constant radiance, or a latitude-longitude radiance map.
    samples : int
        Environment samples per pixel (0: no environment).
    seed : int
    """
    mask, n, t, b = _pixels(size)
    wo_world = np.broadcast_to([0.0, 0.0, 1.0], n.shape)
    wo = _local(wo_world, t, b, n)
    l_world = np.asarray(light, float) / np.linalg.norm(light)
    wi = _local(np.broadcast_to(l_world, n.shape), t, b, n)
    f = np.asarray(model.eval(params, wi, wo))
    radiance = f * np.clip(wi[:, 2:3], 0.0, None) * irradiance
    if samples:
        radiance = radiance + _environment(model, params, wo, t, b, n, environment, samples,
                                           seed)
    image = np.zeros((size, size, radiance.shape[1]))
    image[mask] = radiance
    if image.shape[2] == 1:
        image = np.repeat(image, 3, axis=2)
    rot = float(params["rotation"]) if model.anisotropic else 0.0
    return Preview(image, mask, wi, wo, rot)


def _environment(model, params, wo, t, b, n, environment, samples, seed):
    half = max(samples // 2, 1)
    key = jax.random.PRNGKey(seed)
    k1, k2 = jax.random.split(key)
    m = wo.shape[0]
    total = 0.0
    wo_rep = np.repeat(wo, half, axis=0)
    wi_v, _ = model.sample(params, jnp.asarray(wo_rep), k1)
    u = np.asarray(jax.random.uniform(k2, (m * half, 2), dtype=jnp.float64))
    r, a = np.sqrt(u[:, 0]), 2 * math.pi * u[:, 1]
    wi_c = np.stack([r * np.cos(a), r * np.sin(a), np.sqrt(np.clip(1 - u[:, 0], 0, None))], -1)
    for wi_s in (np.asarray(wi_v), wi_c):
        f = np.asarray(model.eval(params, wi_s, wo_rep))
        p_v = np.asarray(model.pdf(params, wi_s, wo_rep))
        cos = np.clip(wi_s[:, 2], 0.0, None)
        p_mix = 0.5 * p_v + 0.5 * cos / math.pi
        weight = np.where(p_mix > 0, cos / np.where(p_mix > 0, p_mix, 1.0), 0.0)
        if np.ndim(environment) == 0:
            le = float(environment)
        else:
            tt, bb, nn = (np.repeat(v, half, axis=0) for v in (t, b, n))
            world = wi_s[:, :1] * tt + wi_s[:, 1:2] * bb + wi_s[:, 2:3] * nn
            le = _env_lookup(np.asarray(environment, float), world)
        total = total + f * weight[:, None] * le
    # Multi-sample balance heuristic with equal counts: (1 / 2 half) sum f cos L / p_mix.
    return np.asarray(total).reshape(m, half, -1).sum(axis=1) / (2 * half)


def _half_coordinates(wi, wo, isotropic):
    """Matching coordinates of direction pairs: ``(theta_h, theta_d)`` for an isotropic fit
    (Rusinkiewicz 1998, azimuths dropped), ``(h_x, h_y, theta_d)`` otherwise."""
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    theta_d = np.arccos(np.clip(np.sum(wi * h, -1), -1.0, 1.0))
    if isotropic:
        return np.stack([np.arccos(np.clip(h[:, 2], -1.0, 1.0)), theta_d], -1)
    return np.stack([h[:, 0], h[:, 1], theta_d], -1)


#: A pixel farther than this from every measured pair (in :func:`_half_coordinates`) is not
#: shaded from the data but painted :data:`NO_DATA` (dark blue, times the panel's median).
MAX_DISTANCE = 0.08
NO_DATA = (0.0, 0.0, 0.3)


def measured_panel(preview: Preview, table, size, irradiance=3.0, isotropic=True):
    """The directional-light term shaded with the measured value of the nearest direction pair
    (nearest in half/difference angles, :func:`_half_coordinates`; patches where the table is
    sparse); pixels without a measured pair within :data:`MAX_DISTANCE` show :data:`NO_DATA`."""
    key = _half_coordinates(np.asarray(table.wi), np.asarray(table.wo), isotropic)
    query = _half_coordinates(preview.wi_light, preview.wo, isotropic)
    values = np.asarray(table.values, float)
    out = np.empty((query.shape[0], values.shape[1]))
    for start in range(0, query.shape[0], 2048):
        q = query[start:start + 2048]
        d = ((q[:, None, :] - key[None, :, :]) ** 2).sum(-1)
        nearest = np.argmin(d, axis=1)
        far = d[np.arange(q.shape[0]), nearest] > MAX_DISTANCE ** 2
        out[start:start + 2048] = np.where(far[:, None], np.nan, values[nearest])
    out = out * np.clip(preview.wi_light[:, 2:3], 0.0, None) * irradiance
    if out.shape[1] == 1:
        out = np.repeat(out, 3, axis=1)
    scale = np.nanmedian(out) if np.any(np.isfinite(out)) else 1.0  # dark beside the sphere
    out = np.where(np.isnan(out), np.asarray(NO_DATA)[None, :] * scale, out)
    image = np.zeros((size, size, out.shape[1]))
    image[preview.mask] = out
    return image


def tangent_overlay(image, preview: Preview, spacing=24, length=9):
    """Draw short lines along the fitted tangent (turned by the rotation) on ``image``."""
    size = image.shape[0]
    out = image.copy()
    c = np.arange(spacing // 2, size, spacing)
    colour = np.array([0.1, 0.9, 0.2]) * max(float(np.percentile(image[preview.mask], 99)), 1e-6)
    for py in c:
        for px in c:
            x, y = (px + 0.5) / size * 2 - 1, 1 - (py + 0.5) / size * 2
            if x * x + y * y >= 0.9:
                continue
            n = np.array([x, y, math.sqrt(1 - x * x - y * y)])
            theta, phi = math.acos(n[1]), math.atan2(n[0], n[2])
            _, t, b = frame_at(np.array(theta), np.array(phi))
            d = math.cos(preview.rotation) * t + math.sin(preview.rotation) * b
            for s in np.linspace(-1, 1, 4 * length):
                qx = int(round(px + s * length * d[0]))
                qy = int(round(py - s * length * d[1]))
                if 0 <= qx < size and 0 <= qy < size:
                    out[qy, qx] = colour
    return out


#: Auto-exposure's key value: the log-average luminance of the sphere maps to this (a mid
#: grey; Reinhard et al. 2002, sec. 3.1).
KEY_VALUE = 0.18
#: Rec.709 luminance weights of linear RGB.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


class Label(NamedTuple):
    """A caption drawn into the PNG: ``text`` at pixel column ``x`` (top edge)."""

    x: int
    text: str


def auto_exposure(image):
    """The scale that maps the log-average luminance of the lit pixels to :data:`KEY_VALUE`.

    Reinhard et al. 2002's "key": ``exposure = a / exp(mean(log(L)))`` over pixels with
    ``L > 0``. A specular sphere is mostly its environment reflection with a small bright
    highlight; scaling the highlight to white instead (the old rule: 99.5th percentile to 1)
    left the rest of a gold sphere at a few percent of white, which sRGB shows as murky olive.
    """
    lum = image @ LUMINANCE
    lit = lum[lum > 0]
    if lit.size == 0:
        return 1.0
    return KEY_VALUE / float(np.exp(np.mean(np.log(lit))))


def tone_map(image, exposure=None):
    """Linear radiance -> display-referred linear RGB in [0, 1].

    ``image * exposure`` (``exposure`` default :func:`auto_exposure`), then Reinhard's
    extended operator on the luminance, ``L (1 + L / Lw^2) / (1 + L)`` with the white point
    ``Lw`` the 99.9th percentile of the scaled luminance (at least 1), applied to the three
    channels by one factor (the hue of the metal is kept: F0's ratios survive), then clipped.
    """
    exposure = auto_exposure(image) if exposure is None else float(exposure)
    x = np.asarray(image, np.float64) * exposure
    lum = x @ LUMINANCE
    lit = lum > 0
    white = max(float(np.percentile(lum[lit], 99.9)) if np.any(lit) else 1.0, 1.0)
    mapped = lum * (1.0 + lum / white ** 2) / (1.0 + lum)
    factor = np.where(lit, mapped / np.where(lit, lum, 1.0), 0.0)
    return np.clip(x * factor[..., None], 0.0, 1.0)


def srgb_encode(x):
    """The sRGB transfer function (IEC 61966-2-1) of linear values in [0, 1]."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def to_png_bytes(image, exposure=None, labels=()) -> bytes:
    """8-bit sRGB PNG of the linear radiance ``image`` (:func:`tone_map`, then sRGB).

    Parameters
    ----------
    image : ndarray (H, W, 3)
        Linear Rec.709 radiance.
    exposure : float, optional
        Scale of the radiance before the tone curve; default :func:`auto_exposure` (the
        log-average luminance to a mid grey).
    labels : sequence of Label
        Captions drawn at the top of the image (white on a dark outline).
    """
    from io import BytesIO

    from PIL import Image, ImageDraw

    srgb = srgb_encode(tone_map(image, exposure))
    picture = Image.fromarray((srgb * 255 + 0.5).astype(np.uint8))
    if labels:
        draw = ImageDraw.Draw(picture)
        for label in labels:
            draw.text((label.x + 4, 3), label.text, fill=(255, 255, 255),
                      stroke_width=2, stroke_fill=(0, 0, 0))
    buf = BytesIO()
    picture.save(buf, format="PNG")
    return buf.getvalue()
