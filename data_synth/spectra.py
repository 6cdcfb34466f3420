"""Metal reflectance from tabulated spectral complex IOR, integrated to linear Rec.709 RGB.

The chain, stated once and used by every metal preset:

1. ``n(lambda)``, ``k(lambda)`` from the tables in ``data_synth/data/<Sym>_nk.csv`` (their
   source is cited in each file: the luxpop.com database as shipped with Mitsuba 0.6),
   interpolated linearly in ``n`` and ``k`` onto the integration grid.
2. Fresnel reflectance at normal incidence per wavelength,
   ``R(lambda) = ((n - 1)^2 + k^2) / ((n + 1)^2 + k^2)``
   (:func:`microfit.fresnel.f0_from_conductor`; Born & Wolf, sec. 14.4), or at an angle
   (:func:`microfit.fresnel.conductor`).
3. The reflectance spectrum, lit by CIE standard illuminant D65, is integrated against the
   CIE 1931 2-degree standard observer from 360 to 830 nm in 1 nm steps (colour-science,
   ``sd_to_XYZ(..., method="Integration")``), converted to linear Rec.709 RGB with the sRGB
   colourspace matrix (D65 white, so no chromatic adaptation), and divided by the RGB of a
   perfect reflector integrated the same way, so that ``R = 1`` maps to ``(1, 1, 1)``.

colour-science is imported inside these functions only: ``import data_synth`` and
``import microfit`` stay light.

Gold's red channel comes out above 1 (1.022): gold's reflectance is outside the Rec.709
gamut. :func:`f0_rgb` returns the unclipped value; the presets clip F0 to [0, 1] for the Schlick
model (whose ``f0`` must lie there), as the published tables do.

References
----------
M. Born, E. Wolf, *Principles of Optics*, 7th ed., Cambridge University Press, 1999, sec. 14.4.
CIE 015:2018, *Colorimetry*, 4th ed. (D65, the 1931 2-degree observer, tristimulus integration).
ITU-R BT.709-6 (Rec.709 primaries, D65 white).
T. Mansencal et al., colour-science (the ``colour`` Python package), https://www.colour-science.org.
T. Akenine-Moller et al., *Real-Time Rendering*, 4th ed., 2018, table 9.2 (published linear
F0 of metals, used by the tests).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

__all__ = [
    "METALS",
    "ILLUMINANT",
    "OBSERVER",
    "WAVELENGTHS_NM",
    "SpectralIOR",
    "load_ior",
    "reflectance_to_rgb",
    "f0_rgb",
    "fresnel_rgb",
    "conductor_ior_rgb",
    "spectral_settings",
]

#: Metals with a tabulated spectral IOR: symbol -> English name.
METALS = {"Au": "gold", "Ag": "silver", "Cu": "copper", "Al": "aluminium", "Cr": "chromium"}

#: The illuminant and observer of the RGB integration (colour-science names).
ILLUMINANT = "D65"
OBSERVER = "CIE 1931 2 Degree Standard Observer"

#: Integration grid: 360 to 830 nm in 1 nm steps (the CIE 1931 tables' native range and step).
WAVELENGTHS_NM = (360.0, 830.0, 1.0)


@dataclass(frozen=True)
class SpectralIOR:
    """A tabulated complex index of refraction ``n + i k``.

    Attributes
    ----------
    symbol : str
        Chemical symbol (``"Au"``).
    wavelength_nm, n, k : ndarray, shape (M,)
        Vacuum wavelength in nm (increasing) and the real and imaginary parts of the IOR.
    source : str
        The file's comment header, naming the data source.
    """

    symbol: str
    wavelength_nm: np.ndarray
    n: np.ndarray
    k: np.ndarray
    source: str

    def at(self, wavelength_nm):
        """``(n, k)`` linearly interpolated at ``wavelength_nm`` (must lie inside the table)."""
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        lo, hi = self.wavelength_nm[0], self.wavelength_nm[-1]
        if np.any(wl < lo) or np.any(wl > hi):
            raise ValueError(
                f"{self.symbol}: wavelengths outside the table's range [{lo}, {hi}] nm"
            )
        return np.interp(wl, self.wavelength_nm, self.n), np.interp(wl, self.wavelength_nm, self.k)


def _check_metal(symbol):
    if symbol not in METALS:
        raise ValueError(
            f"no spectral IOR table for {symbol!r}; available: {', '.join(sorted(METALS))}"
        )


@functools.lru_cache(maxsize=None)
def load_ior(symbol: str) -> SpectralIOR:
    """Read ``data_synth/data/<symbol>_nk.csv`` (comment lines ``#``, header, then rows)."""
    _check_metal(symbol)
    text = resources.files("data_synth").joinpath("data", f"{symbol}_nk.csv").read_text("utf-8")
    comments, rows = [], []
    for line in text.splitlines():
        if line.startswith("#"):
            comments.append(line[1:].strip())
        elif line.strip() and not line.startswith("wavelength_nm"):
            rows.append([float(x) for x in line.split(",")])
    table = np.asarray(rows, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != 3 or np.any(np.diff(table[:, 0]) <= 0):
        raise ValueError(f"{symbol}_nk.csv: expected increasing wavelength_nm,n,k rows")
    return SpectralIOR(symbol, table[:, 0], table[:, 1], table[:, 2], " ".join(comments))


def _wavelengths():
    start, stop, step = WAVELENGTHS_NM
    return np.arange(start, stop + 0.5 * step, step)


@functools.lru_cache(maxsize=1)
def _integrator():
    """Per-wavelength weights ``W`` (3, L) with ``RGB = W @ R(lambda)``; white maps to 1."""
    try:
        import colour  # deliberately local: never imported by `import microfit`
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "data-synth needs colour-science for the spectral F0 integration: "
            "pip install -e '.[synth]' (or pip install colour-science)") from None

    start, stop, step = WAVELENGTHS_NM
    shape = colour.SpectralShape(start, stop, step)
    cmfs = colour.MSDS_CMFS[OBSERVER].copy().align(shape)
    illuminant = colour.SDS_ILLUMINANTS[ILLUMINANT].copy().align(shape)
    wl = _wavelengths()
    to_rgb = np.asarray(colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB, dtype=np.float64)
    # colour.sd_to_XYZ(method="Integration") is X = k sum(S xbar R dlambda) with
    # k = 100 / sum(S ybar dlambda): linear in R, so its per-wavelength weights are S xbar k.
    # (tests/synth/test_synth_presets.py checks this against sd_to_XYZ itself.)
    s_cmf = np.asarray(cmfs.values, np.float64) * np.asarray(illuminant.values, np.float64)[:, None]
    xyz_weights = (s_cmf / np.sum(s_cmf[:, 1])).T  # (3, L); a perfect reflector has Y = 1
    weights = to_rgb @ xyz_weights
    white = weights.sum(axis=1)
    return weights / white[:, None], colour.__version__


def reflectance_to_rgb(reflectance):
    """Linear Rec.709 RGB of reflectance spectra sampled on :data:`WAVELENGTHS_NM`.

    Parameters
    ----------
    reflectance : array_like, shape (..., L)
        Reflectance at each wavelength of the 360-830 nm, 1 nm grid (``L = 471``).

    Returns
    -------
    ndarray, shape (..., 3)
        Linear RGB under D65 with the CIE 1931 2-degree observer; a perfect reflector gives
        exactly (1, 1, 1).
    """
    weights, _ = _integrator()
    r = np.asarray(reflectance, dtype=np.float64)
    if r.shape[-1] != weights.shape[1]:
        raise ValueError(f"expected {weights.shape[1]} wavelengths, got {r.shape[-1]}")
    return r @ weights.T


def f0_rgb(symbol: str) -> np.ndarray:
    """Normal-incidence reflectance of a metal as linear Rec.709 RGB (unclipped).

    Examples
    --------
    >>> import numpy as np
    >>> np.round(f0_rgb("Cu"), 3)  # doctest: +SKIP
    array([0.955, 0.638, 0.538])
    """
    from microfit.fresnel import f0_from_conductor

    n, k = load_ior(symbol).at(_wavelengths())
    return reflectance_to_rgb(np.asarray(f0_from_conductor(n, k)))


def fresnel_rgb(symbol: str, cos_theta) -> np.ndarray:
    """Unpolarised conductor Fresnel reflectance at ``cos_theta`` (shape (A,)), RGB (A, 3).

    Each angle's reflectance spectrum (:func:`microfit.fresnel.conductor` per wavelength) is
    integrated as in :func:`reflectance_to_rgb`.
    """
    import jax

    from microfit.fresnel import conductor

    n, k = load_ior(symbol).at(_wavelengths())
    c = np.asarray(cos_theta, dtype=np.float64)
    with jax.enable_x64(True):
        spectra = np.asarray(conductor(c[:, None], n[None, :], k[None, :]))
    return reflectance_to_rgb(spectra)


_conductor_jit = None


def _conductor(c, n, k):
    """:func:`microfit.fresnel.conductor` in float64 on host arrays (compiled once per shape)."""
    import jax

    from microfit.fresnel import conductor

    global _conductor_jit
    if _conductor_jit is None:
        _conductor_jit = jax.jit(conductor)
    with jax.enable_x64(True):
        return np.asarray(_conductor_jit(np.asarray(c, np.float64), np.asarray(n, np.float64),
                                         np.asarray(k, np.float64)))


#: Bounds of the per-channel (n, k) fit: microfit's parameter ranges (microfit.params.SPECS).
_N_BOUNDS = (1e-3, 10.0)
_K_BOUNDS = (0.0, 20.0)


@functools.lru_cache(maxsize=None)
def conductor_ior_rgb(symbol: str) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    """Per-channel ``(eta, k)`` whose conductor Fresnel best matches the metal's RGB Fresnel.

    A three-channel conductor cannot reproduce a spectral one exactly. This fits, per RGB
    channel, the ``(eta_c, k_c)`` that minimise the squared difference between
    ``conductor(cos, eta_c, k_c)`` and the RGB-integrated spectral Fresnel curve
    :func:`fresnel_rgb` (clipped to [0, 1]) at 90 angles, ``theta = 0 .. 89`` degrees,
    within microfit's bounds (``eta`` in [1e-3, 10], ``k`` in [0, 20]). A channel whose
    reflectance exceeds 1 (gold's red) ends at the bound ``k = 20``.

    Returns
    -------
    eta, k : tuple of 3 floats
    rms : float
        Root-mean-square residual of the fit over all channels and angles.
    """
    theta = np.deg2rad(np.arange(0.0, 90.0, 1.0))
    cos_t = np.cos(theta)
    target = np.clip(fresnel_rgb(symbol, cos_t), 0.0, 1.0)
    etas, ks, sq = [], [], []
    for ch in range(3):
        y = target[:, ch]
        # Coarse grid (log eta, k), then projected Gauss-Newton on (log eta, k).
        grid_ln_n = np.linspace(math.log(_N_BOUNDS[0]), math.log(_N_BOUNDS[1]), 81)
        grid_k = np.linspace(*_K_BOUNDS, 81)
        gn, gk = np.meshgrid(grid_ln_n, grid_k, indexing="ij")
        err = ((_conductor(cos_t, np.exp(gn)[..., None], gk[..., None]) - y) ** 2).sum(-1)
        i, j = np.unravel_index(np.argmin(err), err.shape)
        p = np.array([gn[i, j], gk[i, j]])
        lower = np.array([math.log(_N_BOUNDS[0]), _K_BOUNDS[0]])
        upper = np.array([math.log(_N_BOUNDS[1]), _K_BOUNDS[1]])

        def residual(q):
            return _conductor(cos_t, math.exp(q[0]), q[1]) - y

        lam = 1e-3
        r = residual(p)
        for _ in range(200):
            h = 1e-7
            jac = np.stack(
                [(residual(p + h * e) - residual(p - h * e)) / (2 * h) for e in np.eye(2)], -1
            )
            a = jac.T @ jac
            g = jac.T @ r
            step = -np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), g)
            q = np.clip(p + step, lower, upper)
            rq = residual(q)
            if rq @ rq < r @ r:
                converged = np.max(np.abs(q - p)) < 1e-12
                p, r, lam = q, rq, max(lam / 10, 1e-12)
                if converged:
                    break
            else:
                lam *= 10
                if lam > 1e12:
                    break
        etas.append(float(math.exp(p[0])))
        ks.append(float(p[1]))
        sq.append(float(r @ r))
    rms = math.sqrt(sum(sq) / (3 * cos_t.size))
    return tuple(etas), tuple(ks), rms


def spectral_settings() -> dict:
    """The integration settings, as recorded in sidecars (imports colour for its version)."""
    _, colour_version = _integrator()
    start, stop, step = WAVELENGTHS_NM
    return {
        "illuminant": ILLUMINANT,
        "observer": OBSERVER,
        "wavelength_range_nm": [start, stop],
        "wavelength_step_nm": step,
        "method": "colour.sd_to_XYZ(method='Integration'), sRGB XYZ->RGB matrix, "
        "normalised so that a perfect reflector is (1, 1, 1)",
        "rgb": "linear Rec.709",
        "colour_science_version": colour_version,
    }
