"""A plain-numpy microfacet BRDF: the baseline of the benchmarks.

Written from the papers, not from microfit's code, so that a benchmark compares microfit with
an independent implementation of the same BRDF (``tests/core/test_numpy_model.py`` proves that the
two agree to 1e-10 in float64, values and derivatives):

``f(wi, wo) = F(wi.h) D(h) G2(wi, wo) / (4 cos(theta_i) cos(theta_o)) [+ rho / pi]``

- ``D``: GGX / Trowbridge-Reitz (Walter et al. 2007, eq. 33; anisotropic: Heitz 2014,
  eq. 85) or Beckmann (Walter 2007, eq. 25; Heitz 2014, eq. 83), written with the tangent of
  the half vector: ``tan^2(theta) cos^2(phi) / ax^2 + tan^2(theta) sin^2(phi) / ay^2``.
- ``G2``: height-correlated Smith ``1 / (1 + Lambda(wi) + Lambda(wo))`` (Heitz 2014, eq. 99)
  with ``Lambda`` of the projected roughness ``alpha_o = sqrt(ax^2 cos^2 phi + ay^2 sin^2 phi)``
  (Heitz 2014, eq. 80): GGX ``(-1 + sqrt(1 + 1/a^2)) / 2`` (eq. 86) and Beckmann
  ``(erf(a) - 1) / 2 + exp(-a^2) / (2 a sqrt(pi))`` (eq. 72), ``a = 1 / (alpha_o tan theta)``.
- ``F``: Schlick (1994) ``F0 + (1 - F0) (1 - cos theta_d)^5``.
- Anisotropy orientation: the tangent is ``t = (cos phi0, sin phi0, 0)``, the bitangent
  ``b = (-sin phi0, cos phi0, 0)``; azimuths are measured from ``t`` (DESIGN.md conventions).

Directions at or below the horizon give 0. Two guards match the numerics of any careful
implementation (and microfit's): roughness below ``ALPHA_MIN`` and cosines below ``COS_MIN``
are clamped.

The analytic derivatives (:meth:`NumpyBRDF.jacobian_channels`) are hand-derived from the same
formulas (GGX ``dLambda/dt = 1 / (4 sqrt(1 + t))``; Beckmann ``dLambda/da = -exp(-a^2) /
(2 sqrt(pi) a^2)``), so the scipy baseline can be given an exact Jacobian as well as its
default finite differences.

References
----------
B. Walter, S. Marschner, H. Li, K. Torrance, "Microfacet Models for Refraction through Rough
Surfaces", EGSR 2007.
E. Heitz, "Understanding the Masking-Shadowing Function in Microfacet-Based BRDFs", JCGT 3(2),
2014.
C. Schlick, "An Inexpensive BRDF Model for Physically-based Rendering", CGF 13(3), 1994.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import erf

__all__ = ["NumpyBRDF", "Geometry", "LogResidualProblem", "ALPHA_MIN", "COS_MIN"]

ALPHA_MIN = 1e-6
COS_MIN = 1e-7
_SQRT_PI = math.sqrt(math.pi)


@dataclass
class Geometry:
    """The parameter-independent part of a set of direction pairs (computed once per fit)."""

    ix: np.ndarray
    iy: np.ndarray
    iz: np.ndarray
    ox: np.ndarray
    oy: np.ndarray
    oz: np.ndarray
    hx: np.ndarray
    hy: np.ndarray
    hz: np.ndarray
    cos_i: np.ndarray
    cos_o: np.ndarray
    schlick_w: np.ndarray  # (1 - cos theta_d)^5
    valid: np.ndarray


class NumpyBRDF:
    """GGX/Beckmann, isotropic or anisotropic, height-correlated Smith, Schlick, optional Lambert.

    Parameters are a dict: ``alpha`` (isotropic) or ``alpha_x``, ``alpha_y``, ``rotation``;
    ``f0`` of shape ``(C,)``; ``diffuse_albedo`` of shape ``(C,)`` when ``diffuse``.
    """

    def __init__(self, ndf="ggx", anisotropic=False, diffuse=False):
        if ndf not in ("ggx", "beckmann"):
            raise ValueError(f"unknown ndf {ndf!r}; valid: 'ggx', 'beckmann'")
        self.ndf = ndf
        self.anisotropic = bool(anisotropic)
        self.diffuse = bool(diffuse)

    @property
    def roughness_names(self):
        return ("alpha_x", "alpha_y", "rotation") if self.anisotropic else ("alpha",)

    # ------------------------------------------------------------------ geometry
    @staticmethod
    def geometry(wi, wo, dtype=np.float64):
        wi = np.asarray(wi, dtype)
        wo = np.asarray(wo, dtype)
        ix, iy, iz = (np.ascontiguousarray(wi[:, k]) for k in range(3))
        ox, oy, oz = (np.ascontiguousarray(wo[:, k]) for k in range(3))
        valid = (iz > 0) & (oz > 0)
        hx, hy, hz = ix + ox, iy + oy, iz + oz
        norm = np.sqrt(hx * hx + hy * hy + hz * hz)
        norm[~valid] = 1.0
        hx, hy, hz = hx / norm, hy / norm, hz / norm
        hz[~valid] = 1.0
        cos_d = np.clip(ix * hx + iy * hy + iz * hz, 0.0, 1.0)
        w = 1.0 - cos_d
        w2 = w * w
        return Geometry(ix, iy, iz, ox, oy, oz, hx, hy, hz,
                        np.clip(iz, COS_MIN, 1.0), np.clip(oz, COS_MIN, 1.0),
                        w2 * w2 * w, valid)

    # ------------------------------------------------------------------ pieces
    def _frame(self, params, g):
        """Tangent-frame x/y components of h, wi, wo, and (ax, ay)."""
        if not self.anisotropic:
            a = max(float(params["alpha"]), ALPHA_MIN)
            return (g.hx, g.hy), (g.ix, g.iy), (g.ox, g.oy), a, a
        phi0 = float(params["rotation"])
        c, s = math.cos(phi0), math.sin(phi0)

        def tb(x, y):  # components along t and b
            return c * x + s * y, c * y - s * x

        ax = max(float(params["alpha_x"]), ALPHA_MIN)
        ay = max(float(params["alpha_y"]), ALPHA_MIN)
        return tb(g.hx, g.hy), tb(g.ix, g.iy), tb(g.ox, g.oy), ax, ay

    def _t(self, vt, vb, cz, ax, ay):
        """``1/a^2 = alpha_o^2 tan^2(theta) = (ax^2 v_t^2 + ay^2 v_b^2) / v_z^2``."""
        if self.anisotropic:
            return (ax * ax * vt * vt + ay * ay * vb * vb) / (cz * cz)
        return ax * ax * (vt * vt + vb * vb) / (cz * cz)

    def _lambda(self, t):
        """Smith Lambda as a function of ``t = 1/a^2`` and its derivative ``dLambda/dt``."""
        if self.ndf == "ggx":
            root = np.sqrt(1.0 + t)
            return 0.5 * (root - 1.0), 0.25 / root
        pos = t > 0
        a = 1.0 / np.sqrt(np.where(pos, t, 1.0))
        e = np.exp(-a * a)
        lam = 0.5 * (erf(a) - 1.0) + e / (2.0 * _SQRT_PI * a)
        return np.where(pos, lam, 0.0), np.where(pos, a * e / (4.0 * _SQRT_PI), 0.0)

    # ------------------------------------------------------------------ the BRDF
    def _terms(self, params, g, derivatives=False):
        (ht, hb), (it, ib), (ot, ob), ax, ay = self._frame(params, g)
        hz2 = g.hz * g.hz
        # q = tan^2(theta_h) (cos^2 phi_h / ax^2 + sin^2 phi_h / ay^2)
        qx = ht * ht / (ax * ax * hz2)
        qy = hb * hb / (ay * ay * hz2)
        q = qx + qy
        norm = math.pi * ax * ay
        if self.ndf == "ggx":
            one_q = 1.0 + q
            d = 1.0 / (norm * hz2 * hz2 * one_q * one_q)
        else:
            d = np.exp(-q) / (norm * hz2 * hz2)
        t_i = self._t(it, ib, g.cos_i, ax, ay)
        t_o = self._t(ot, ob, g.cos_o, ax, ay)
        lam_i, dlam_i = self._lambda(t_i)
        lam_o, dlam_o = self._lambda(t_o)
        g2 = 1.0 / (1.0 + lam_i + lam_o)
        spec = d * g2 / (4.0 * g.cos_i * g.cos_o)
        spec = np.where(g.valid, spec, 0.0)
        if not derivatives:
            return spec, None
        # d log(D G2) / d(roughness parameters).
        dq = (-2.0 / (1.0 + q)) if self.ndf == "ggx" else -1.0  # d log D / dq
        if self.anisotropic:
            ci2, co2 = g.cos_i * g.cos_i, g.cos_o * g.cos_o
            dq_dax, dq_day = -2.0 * qx / ax, -2.0 * qy / ay
            dq_drot = 2.0 * ht * hb * (1.0 / (ax * ax) - 1.0 / (ay * ay)) / hz2
            dti = (2.0 * ax * it * it / ci2, 2.0 * ay * ib * ib / ci2,
                   2.0 * (ax * ax - ay * ay) * it * ib / ci2)
            dto = (2.0 * ax * ot * ot / co2, 2.0 * ay * ob * ob / co2,
                   2.0 * (ax * ax - ay * ay) * ot * ob / co2)
            dlogd = (-1.0 / ax + dq * dq_dax, -1.0 / ay + dq * dq_day, dq * dq_drot)
            dlog = tuple(
                dlogd[k] - g2 * (dlam_i * dti[k] + dlam_o * dto[k]) for k in range(3)
            )
        else:
            a = ax
            dlogd = -2.0 / a + dq * (-2.0 * q / a)
            dlog = (dlogd - g2 * (dlam_i * 2.0 * t_i / a + dlam_o * 2.0 * t_o / a),)
        return spec, dlog

    def eval_channels(self, params, g):
        """BRDF values per channel: a list of ``C`` arrays of shape ``(N,)``."""
        spec, _ = self._terms(params, g)
        f0 = np.atleast_1d(np.asarray(params["f0"], np.float64))
        out = []
        for c in range(f0.size):
            f = spec * (f0[c] + (1.0 - f0[c]) * g.schlick_w)
            if self.diffuse:
                rho = np.atleast_1d(params["diffuse_albedo"])
                f = f + float(rho[c if rho.size > 1 else 0]) / math.pi
            out.append(np.where(g.valid, f, 0.0).astype(g.hz.dtype, copy=False))
        return out

    def eval(self, params, wi, wo, dtype=np.float64):
        """BRDF values, shape ``(N, C)``, in 1/sr."""
        return np.stack(self.eval_channels(params, self.geometry(wi, wo, dtype)), axis=-1)

    def param_labels(self, n_channels):
        labels = list(self.roughness_names) + [f"f0[{c}]" for c in range(n_channels)]
        if self.diffuse:
            labels += [f"diffuse_albedo[{c}]" for c in range(n_channels)]
        return labels

    def jacobian_channels(self, params, g):
        """Values and derivatives per channel: ``(f_c, df_c/dp)``, ``df_c/dp`` of shape ``(N, P)``.

        ``p`` is ordered as :meth:`param_labels` (roughness, F0 per channel, albedo per
        channel); derivatives are with respect to the constrained parameters.
        """
        spec, dlog = self._terms(params, g, derivatives=True)
        f0 = np.atleast_1d(np.asarray(params["f0"], np.float64))
        n_c, n_r = f0.size, len(self.roughness_names)
        n_p = n_r + n_c * (2 if self.diffuse else 1)
        out = []
        for c in range(n_c):
            fres = f0[c] + (1.0 - f0[c]) * g.schlick_w
            fs = spec * fres
            jac = np.zeros((g.hz.size, n_p), g.hz.dtype)
            for k in range(n_r):
                jac[:, k] = np.where(g.valid, fs * dlog[k], 0.0)
            jac[:, n_r + c] = spec * (1.0 - g.schlick_w)
            f = fs
            if self.diffuse:
                rho = np.atleast_1d(params["diffuse_albedo"])
                f = f + float(rho[c]) / math.pi
                jac[:, n_r + n_c + c] = np.where(g.valid, 1.0 / math.pi, 0.0)
            out.append((np.where(g.valid, f, 0.0), jac))
        return out


class LogResidualProblem:
    """The log-residual least-squares problem of microfit's default loss, for scipy.

    ``r = log(f + eps) - log(y + eps)`` per sample and channel (channels concatenated).
    ``eps`` (one per channel) defaults to ``1e-6`` times the channel's largest value;
    ``bench_fit.py`` passes microfit's own (``lsq._data_args``), so that the two minimise the
    same loss whatever microfit's default becomes. The solver variable
    is ``x = (log alpha..., rotation, f0..., albedo...)``: roughness on a log scale (what a
    careful scipy user would write), the colours as they are.

    The parameter-independent geometry (half vectors, cosines, the Schlick weight) is
    computed once; ``recompute_geometry=True`` recomputes it in every call instead, like a
    straightforward ``f(params, wi, wo)`` (and like microfit's residual).
    """

    def __init__(self, brdf, wi, wo, y, recompute_geometry=False, eps=None):
        self.brdf = brdf
        self.geom = brdf.geometry(wi, wo)
        self._dirs = (np.asarray(wi, np.float64), np.asarray(wo, np.float64))
        self.recompute_geometry = recompute_geometry
        y = np.asarray(y, np.float64)
        self.n_channels = y.shape[1]
        if eps is None:
            eps = [1e-6 * np.max(y[:, c]) for c in range(y.shape[1])]
        self.eps = np.broadcast_to(np.asarray(eps, np.float64), (y.shape[1],)).copy()
        self.log_y = [np.log(y[:, c] + self.eps[c]) for c in range(self.n_channels)]
        self.labels = brdf.param_labels(self.n_channels)
        self.nfev = 0
        self.njev = 0

    def _log_scaled(self):
        return [name in ("alpha", "alpha_x", "alpha_y") for name in self.brdf.roughness_names]

    def to_x(self, params):
        x = []
        for name, log in zip(self.brdf.roughness_names, self._log_scaled()):
            x.append(math.log(float(params[name])) if log else float(params[name]))
        x += list(np.broadcast_to(np.asarray(params["f0"], float), (self.n_channels,)))
        if self.brdf.diffuse:
            x += list(np.broadcast_to(np.asarray(params["diffuse_albedo"], float),
                                      (self.n_channels,)))
        return np.asarray(x, np.float64)

    def params(self, x):
        out = {}
        n_r = len(self.brdf.roughness_names)
        for k, (name, log) in enumerate(zip(self.brdf.roughness_names, self._log_scaled())):
            out[name] = math.exp(x[k]) if log else float(x[k])
        out["f0"] = np.asarray(x[n_r : n_r + self.n_channels])
        if self.brdf.diffuse:
            out["diffuse_albedo"] = np.asarray(x[n_r + self.n_channels :])
        return out

    def residual(self, x):
        self.nfev += 1
        geom = self.brdf.geometry(*self._dirs) if self.recompute_geometry else self.geom
        f = self.brdf.eval_channels(self.params(x), geom)
        return np.concatenate(
            [np.log(f[c] + self.eps[c]) - self.log_y[c] for c in range(self.n_channels)]
        )

    def jacobian(self, x):
        """Exact ``dr/dx`` (chain rule through ``log alpha``)."""
        self.njev += 1
        params = self.params(x)
        geom = self.brdf.geometry(*self._dirs) if self.recompute_geometry else self.geom
        blocks = []
        for c, (f, jac) in enumerate(self.brdf.jacobian_channels(params, geom)):
            blocks.append(jac / (f + self.eps[c])[:, None])
        jac = np.concatenate(blocks, axis=0)
        for k, log in enumerate(self._log_scaled()):
            if log:
                jac[:, k] *= math.exp(x[k])
        return jac

    def bounds(self):
        """Bounds of ``x`` for scipy's ``trf`` (microfit's parameter bounds)."""
        lo, hi = [], []
        for name, log in zip(self.brdf.roughness_names, self._log_scaled()):
            lo.append(math.log(1e-4) if log else -math.pi)
            hi.append(0.0 if log else math.pi)
        n_col = self.n_channels * (2 if self.brdf.diffuse else 1)
        return np.array(lo + [0.0] * n_col), np.array(hi + [1.0] * n_col)
