"""Shared cases of the fitting tests: synthetic tables with known truth, and their comparison.

Every table is drawn by :mod:`data_synth` (the truth is evaluated in float64 on the very
directions the table holds, so a noise-free table is exact), cached per process so the
tests that share a table also share the compiled fit (same configuration, same shapes:
:data:`microfit.fitting._compile.COMPILE_STATS` does not grow).

Sources
-------
- Presets and their truth: ``data_synth/presets.py`` (gold, copper, brushed-aluminium,
  rough-plastic; metal F0 from the tabulated spectral IOR, conductor ``(eta, k)`` fitted to
  the RGB Fresnel curve).
- The anisotropic equivalence ``(alpha_x, alpha_y, phi) ~ (alpha_y, alpha_x, phi + pi/2)``
  and the pi-periodicity in ``phi``: rotating the tangent frame by pi/2 swaps the slope axes
  (Heitz 2014, sec. 5.3, the stretched/rotated anisotropic distributions).
"""

from __future__ import annotations

import math
import warnings
from functools import lru_cache

import numpy as np

import microfit
from data_synth.generate import synthesize

#: Samples of the small tables (one coarse stage: ``lsq.COARSE_SIZE`` = 2000, so these are
#: fitted whole, and every test on them shares one compiled solve per configuration).
N_SMALL = 2000

#: Noise-free recovery cases: name -> (preset, overrides). Together they cover GGX and
#: Beckmann, isotropic and anisotropic, with and without a Lambertian lobe, a rotated tangent
#: (also one given with alpha_x < alpha_y, which the fit reports canonicalised), and a
#: conductor (complex IOR) Fresnel term. The heavy configurations are monochrome (one
#: channel): the math is the same, the compile is about half as long.
RECOVERY_CASES = {
    "ggx-iso": ("copper", None),
    "ggx-iso-diffuse": ("rough-plastic", None),
    "ggx-aniso-rotated": ("brushed-aluminium", None),
    "ggx-aniso-swapped": (
        None,
        dict(ndf="ggx", anisotropic=True, alpha_x=0.05, alpha_y=0.2, rotation_deg=-50.0,
             f0=[0.9, 0.6, 0.5]),
    ),
    "beckmann-iso-diffuse": (
        None,
        dict(ndf="beckmann", diffuse=True, alpha=0.15, f0=0.04, diffuse_albedo=0.3),
    ),
    "beckmann-aniso": (
        None,
        dict(ndf="beckmann", anisotropic=True, alpha_x=0.3, alpha_y=0.1, rotation_deg=20.0,
             f0=0.9),
    ),
    # Copper's green channel: (eta, k) from data_synth.spectra.conductor_ior_rgb("Cu").
    "ggx-conductor": (None, dict(fresnel="conductor", alpha=0.1225, eta=0.976, k=2.621)),
}


def _freeze(params):
    return None if params is None else tuple(sorted(
        (k, tuple(v) if isinstance(v, list) else v) for k, v in params.items()))


def _thaw(frozen):
    return None if frozen is None else {
        k: list(v) if isinstance(v, tuple) else v for k, v in frozen}


@lru_cache(maxsize=None)
def _synth(material, frozen, samples, noise, seed, geometry, options):
    return synthesize(material, _thaw(frozen), geometry=geometry, samples=samples,
                      noise=noise, seed=seed, geometry_options=dict(options) or None)


def synth(material=None, params=None, *, samples=N_SMALL, noise=None, seed=0,
          geometry="random", with_sigma=False, **options):
    """``(MeasurementTable, Truth)`` of a data-synth table (cached).

    ``with_sigma``: keep the per-sample sigma the noise model reports (as a CSV would).
    """
    tab = _synth(material, _freeze(params), samples, noise, seed, geometry,
                 tuple(sorted(options.items())))
    sigma = tab.sigma if with_sigma else None
    table = microfit.MeasurementTable.from_arrays(tab.wi, tab.wo, tab.values, sigma=sigma)
    return table, tab.truth


def recovery_case(name, **kwargs):
    material, params = RECOVERY_CASES[name]
    return synth(material, params, **kwargs)


def wrap_rotation(rot):
    """Rotation modulo pi into (-pi/2, pi/2]."""
    return math.pi / 2 - np.mod(math.pi / 2 - rot, math.pi)


def canonical_truth(truth):
    """The truth's parameters in the representative a fit reports.

    Anisotropic: ``alpha_x >= alpha_y`` (else swapped, rotation + pi/2) and rotation in
    (-pi/2, pi/2]; isotropic: unchanged. Values as float / float64 arrays.
    """
    params = {k: (np.asarray(v, np.float64) if np.ndim(v) else float(v))
              for k, v in truth.params.items()}
    if truth.model.anisotropic:
        if params["alpha_x"] < params["alpha_y"]:
            params["alpha_x"], params["alpha_y"] = params["alpha_y"], params["alpha_x"]
            params["rotation"] += math.pi / 2
        params["rotation"] = float(wrap_rotation(params["rotation"]))
    return params


def free_entries(result):
    """``[(label, value, stderr)]`` for every free entry (the covariance's order)."""
    out = []
    for label in result.covariance_names:
        name, _, index = label.partition("[")
        value, err = result.params[name], result.stderr[name]
        if index:
            i = int(index.rstrip("]"))
            value, err = np.asarray(value)[i], np.asarray(err)[i]
        out.append((label, float(value), float(err)))
    return out


def entry(params, label):
    """The value of one entry label (``"alpha"``, ``"f0[1]"``) in a parameter dict."""
    name, _, index = label.partition("[")
    value = params[name]
    return float(np.asarray(value)[int(index.rstrip("]"))] if index else value)


def fit_quiet(table, model, **kwargs):
    """``microfit.fit`` with its convergence warnings recorded: ``(result, [messages])``.

    Other warnings are passed on unchanged.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = microfit.fit(table, model, **kwargs)
    mine = [w for w in caught if issubclass(w.category, microfit.ConvergenceWarning)]
    for w in caught:
        if w not in mine:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return result, [str(w.message) for w in mine]


def near_normal_table(f_of, n, max_theta_deg, seed, noise):
    """A table whose directions lie within ``max_theta_deg`` of the normal.

    ``f_of(wi, wo)`` gives the true values ``(N, C)``; ``noise(f, e)`` maps them and standard
    normal draws ``e`` (same shape) to the measured values. Returns ``(table, f, e)``.
    """
    rng = np.random.default_rng(seed)
    zmin = math.cos(math.radians(max_theta_deg))

    def cap(size):
        z = zmin + (1.0 - zmin) * rng.random(size)  # uniform in solid angle on the cap
        phi = 2.0 * math.pi * rng.random(size)
        r = np.sqrt(1.0 - z * z)
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)

    wi, wo = cap(n), cap(n)
    f = np.asarray(f_of(wi, wo), np.float64)
    e = rng.standard_normal(f.shape)
    return microfit.MeasurementTable.from_arrays(wi, wo, noise(f, e)), f, e


#: Samples of a noise-free recovery table (:func:`noise_free_table`).
N_NOISE_FREE = 300


def _directions(rng, n, min_cos=0.1):
    z = rng.uniform(min_cos, 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def noise_free_table(model, truth, n=N_NOISE_FREE, seed=0):
    """A monochrome table of ``model`` at ``truth`` on random directions (float64)."""
    rng = np.random.default_rng(seed)
    wi, wo = _directions(rng, n), _directions(rng, n)
    values = np.asarray(model.eval(model.params(**truth), wi, wo), np.float64)
    return microfit.MeasurementTable.from_arrays(wi, wo, values)


def recovery_errors(result, truth):
    """``{name: error}``: relative for every free parameter, absolute for the rotation."""
    errors = {}
    for name, value in truth.items():
        got = float(np.ravel(result.params[name])[0])
        if name == "rotation":
            errors[name] = abs(math.remainder(got - value, math.pi))
        else:
            errors[name] = abs(got / value - 1.0)
    return errors


def gold_like_table(n, seed, sigma=False, weight=False):
    """A default-model table (alpha 0.15, F0 (0.9, 0.6, 0.4)) of ``n`` uniform random pairs
    above 3 deg elevation with 2 % log-normal noise; ``sigma``: the noise's own sigma column;
    ``weight``: random weights in [0.5, 2] (the row-count tests' table)."""
    import jax.numpy as jnp

    from microfit.frames import uniform_hemisphere

    model = microfit.Model()
    rng = np.random.default_rng(seed)
    wi = uniform_hemisphere(n, rng, min_elevation_deg=3.0)
    wo = uniform_hemisphere(n, rng, min_elevation_deg=3.0)
    truth = model.params(alpha=0.15, f0=[0.9, 0.6, 0.4], dtype=jnp.float64)
    f = np.asarray(model.eval(truth, wi, wo))
    y = f * np.exp(0.02 * rng.standard_normal(f.shape))
    return microfit.MeasurementTable.from_arrays(
        wi, wo, y, sigma=0.02 * y if sigma else None,
        weight=rng.uniform(0.5, 2.0, n) if weight else None)
