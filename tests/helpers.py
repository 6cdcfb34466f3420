"""Shared cases of the core test suite: configurations, parameters, quadratures, grids (the
stress grid among them), an independent complex-arithmetic Fresnel reference.

Every quadrature here is built in numpy (float64) and only *evaluates* microfit's functions
at its nodes, so an error in microfit cannot leak into the rule that checks it.

Sources
-------
- Configurations: the ``microfit.Model`` keywords of the [core] issue (ndf x anisotropic x
  masking x fresnel x diffuse).
- Slope-space quadrature: a microfacet normal ``m`` has slopes ``(x, y) = (-mx/mz, -my/mz)``
  and ``D(m) cos^4(theta_m) = P22(x, y)`` is the slope density, so
  ``D(m) cos(theta_m) dw_m = P22 dx dy`` and ``dw_m = cos^3(theta_m) dx dy``
  (Walter et al. 2007, sec. 3; Heitz 2014, sec. 2.3 and eq. 11; Heitz & d'Eon 2014,
  "Importance Sampling Microfacet-Based BSDFs using the Distribution of Visible Normals").
  Scaling ``x = alpha_x u``, ``y = alpha_y v`` makes both GGX and Beckmann isotropic in
  ``(u, v)`` ("stretch invariance", Heitz 2014 sec. 5.3). In ``(u, v)`` we integrate in polar
  coordinates whose angle is measured from the normal of the kink line of ``max(0, wo.m)``,
  with ``rho = tan(psi)``: each half-plane of angles is one smooth cell, on which
  Gauss-Legendre converges spectrally (32 nodes: D normalisation to ~1e-8, visible normals to
  ~1e-7, far inside the tests' 1e-4).
- Gauss-Legendre nodes: ``numpy.polynomial.legendre.leggauss``.
- White furnace: the closed form ``E = 1 - ln 2`` of GGX at alpha = 1 and normal incidence
  checks the furnace quadrature (tests/core/test_model.py).
- Reflection Jacobian ``dw_i = 4 (wo.h) dw_h`` (Walter et al. 2007, eq. 14).
"""

from __future__ import annotations

import itertools
import math
import subprocess
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

import microfit

# ----------------------------------------------------------------------------- configurations

#: The configuration values of the [core] issue (written out, not read from microfit, so
#: that an option dropped from the library shows up as a failure, not as a smaller suite).
NDFS = ("ggx", "beckmann")
MASKINGS = ("smith-correlated", "smith-separable", "schlick-direct", "schlick-ibl")
FRESNELS = ("schlick", "conductor", "dielectric")

#: Every static configuration of ``microfit.Model`` the core issue names (96 of them).
CONFIGS = [
    dict(ndf=n, anisotropic=a, masking=m, fresnel=f, diffuse=d)
    for n, a, m, f, d in itertools.product(NDFS, (False, True), MASKINGS, FRESNELS, (False, True))
]


def config_id(config):
    """A short pytest id, e.g. ``ggx-aniso-smith-correlated-schlick-diffuse``."""
    return "-".join(
        [
            config["ndf"],
            "aniso" if config["anisotropic"] else "iso",
            config["masking"],
            config["fresnel"],
        ]
        + (["diffuse"] if config["diffuse"] else [])
    )


CONFIG_IDS = [config_id(c) for c in CONFIGS]


def generic_kwargs(config):
    """Generic (non-degenerate) parameter keywords of a configuration.

    Anisotropic, rotated, RGB colours that differ per channel, f90 != 1, a conductor with
    per-channel (n, k) of the order of gold's, a dielectric with eta > 1 (no total internal
    reflection, so the BRDF is smooth in every parameter).
    """
    if config["anisotropic"]:
        kw = dict(alpha_x=0.35, alpha_y=0.12, rotation=0.4)
    else:
        kw = dict(alpha=0.3)
    kw.update(
        {
            "schlick": dict(f0=[0.9, 0.55, 0.3], f90=[0.95, 0.9, 0.85]),
            "conductor": dict(eta=[0.2, 0.5, 1.3], k=[3.5, 2.4, 1.9]),
            "dielectric": dict(eta=1.5),
        }[config["fresnel"]]
    )
    if config["diffuse"]:
        kw["diffuse_albedo"] = [0.2, 0.35, 0.5]
    return kw


def make_model_and_params(config, dtype=jnp.float64, **overrides):
    model = microfit.Model(**config)
    kw = generic_kwargs(config)
    kw.update(overrides)
    return model, model.params(dtype=dtype, **kw)


# ----------------------------------------------------------------------------- directions


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def sph(theta, phi):
    """numpy ``(sin t cos p, sin t sin p, cos t)``, independent of microfit.frames."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def random_upper_directions(rng, n, min_cos=0.05):
    """``n`` directions uniform on the hemisphere with ``cos(theta) >= min_cos``."""
    z = rng.uniform(min_cos, 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def random_direction_pairs(seed, n, min_cos=0.05):
    """Generic ``(wi, wo)`` pairs above the horizon (no special symmetry)."""
    rng = np.random.default_rng(seed)
    return random_upper_directions(rng, n, min_cos), random_upper_directions(rng, n, min_cos)


# ----------------------------------------------------------------------------- quadrature


@lru_cache(maxsize=None)
def _leggauss(n):
    """Gauss-Legendre nodes and weights on [-1, 1] (numpy.polynomial.legendre.leggauss)."""
    return np.polynomial.legendre.leggauss(n)


def slope_space_rule(wo, alpha_x, alpha_y, n=32):
    """Quadrature over microfacet normals ``m`` with ``wo . m > 0``, in slope space.

    Returns ``(m, weight)`` of shapes ``(..., P, 3)`` and ``(..., P)`` such that
    ``sum(weight * g(m)) ~ integral of g(m) dw_m`` over the ``m`` of the upper hemisphere with
    ``wo . m >= 0``, for ``g`` that are smooth multiples of ``D(m) cos(theta_m)``. ``wo`` has
    shape ``(..., 3)``; ``alpha_x``, ``alpha_y`` broadcast against ``wo[..., 0]``. Use
    ``wo = (0, 0, 1)`` for the whole hemisphere.

    Construction (see the module docstring): ``m = normalize(-x, -y, 1)`` with slopes
    ``x = alpha_x u``, ``y = alpha_y v``. With ``a = (alpha_x wo_x, alpha_y wo_y)`` and ``e``
    its direction, ``wo . m / cos(theta_m) = wo_z - |a| s``, ``s = (u, v) . e``: the kink is
    the line ``s = s0 = wo_z / |a|``. Polar coordinates about the origin with the angle
    ``phi`` measured from ``e``, ``rho = tan(psi)``: for ``|phi| < pi/2`` the region is
    ``psi <= atan2(wo_z, |a| cos(phi))``, otherwise ``psi <= pi/2``. Each of the two
    ``phi`` halves and each ``psi`` interval gets ``n`` Gauss-Legendre nodes, so the
    integrand is smooth on every cell. ``dw_m = cos^3(theta_m) alpha_x alpha_y rho drho dphi``.
    """
    wo = np.asarray(wo, dtype=np.float64)
    ax = np.asarray(alpha_x, dtype=np.float64)[..., None]
    ay = np.asarray(alpha_y, dtype=np.float64)[..., None]
    ax, ay, wx, wy, wz = np.broadcast_arrays(
        ax, ay, wo[..., 0, None], wo[..., 1, None], wo[..., 2, None]
    )
    a_u, a_v = ax * wx, ay * wy
    a_norm = np.hypot(a_u, a_v)
    beta = np.arctan2(a_v, a_u)  # direction of e in the (u, v) plane; 0 when a = 0

    x_ref, w_ref = _leggauss(n)
    # phi relative to e: [-pi/2, pi/2] (bounded by the kink) and [pi/2, 3pi/2] (unbounded)
    phi = np.concatenate([0.5 * math.pi * x_ref, math.pi + 0.5 * math.pi * x_ref])
    wphi = np.concatenate([0.5 * math.pi * w_ref, 0.5 * math.pi * w_ref])
    psi_max = np.arctan2(wz, a_norm * np.maximum(np.cos(phi), 0.0))  # (..., 2n)
    psi = 0.5 * psi_max[..., :, None] * (x_ref + 1.0)  # (..., 2n, n)
    wpsi = 0.5 * psi_max[..., :, None] * w_ref
    rho = np.tan(psi)
    # rho drho dphi, drho = sec^2(psi) dpsi
    jac = wphi[:, None] * wpsi * rho / np.cos(psi) ** 2
    ang = phi[:, None] + beta[..., None]
    u = rho * np.cos(ang)
    v = rho * np.sin(ang)
    x = ax[..., None] * u
    y = ay[..., None] * v
    norm = np.sqrt(1.0 + x * x + y * y)
    m = np.stack([-x / norm, -y / norm, 1.0 / norm], axis=-1)
    weight = jac * ax[..., None] * ay[..., None] / norm**3
    shape = m.shape[:-3] + (-1,)
    return m.reshape(shape + (3,)), weight.reshape(shape)


#: Roughness cases of the normalisation tests: ``(alpha_x, alpha_y)``, ``alpha_y = None`` for
#: the isotropic form. alpha in {1e-2, 0.05, 0.2, 0.5, 1}, anisotropy ratios 1/10 ... 10.
NORMALISATION_ALPHAS = (1e-2, 0.05, 0.2, 0.5, 1.0)
ANISO_RATIOS = (10.0, 3.0, 1.0 / 3.0, 0.1)


def roughness_cases():
    """``[(alpha_x, alpha_y or None)]``: isotropic, then anisotropic with ratios up to 10."""
    cases = [(a, None) for a in NORMALISATION_ALPHAS]
    for a in NORMALISATION_ALPHAS:
        for ratio in ANISO_RATIOS:
            # the larger of the two widths is alpha, so alpha = 1 stays in range
            if ratio >= 1:
                cases.append((a, a / ratio))
            else:
                cases.append((a * ratio, a))
    return cases


def view_directions(thetas_deg=(0.0, 30.0, 60.0, 75.0, 85.0), phis_deg=(0.0, 37.0, 90.0, 200.0)):
    """Viewing directions of the visible-normal and furnace tests (theta up to 85 degrees)."""
    th, ph = np.meshgrid(np.radians(thetas_deg), np.radians(phis_deg), indexing="ij")
    return sph(th.ravel(), ph.ravel())


# ----------------------------------------------------------------------------- jaxpr helpers


def count_primitives(jaxpr):
    """``{primitive name: count}`` of a (closed) jaxpr, recursing into sub-jaxprs."""
    counts = {}

    def visit(jx):
        jx = getattr(jx, "jaxpr", jx)
        for eqn in jx.eqns:
            counts[eqn.primitive.name] = counts.get(eqn.primitive.name, 0) + 1
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    if hasattr(sub, "eqns") or hasattr(getattr(sub, "jaxpr", None), "eqns"):
                        visit(sub)

    visit(jaxpr)
    return counts


# ----------------------------------------------------------------------------- stress grid

#: Polar angles of the stress grid (degrees): the pole, near-pole, grazing down to 89.99,
#: the horizon itself (z = 0 exactly) and below it (those pairs must give exactly 0).
STRESS_THETAS_DEG = (0.0, 1e-3, 10.0, 30.0, 50.0, 70.0, 85.0, 89.0, 89.9, 89.99, 90.0, 120.0)
STRESS_PHIS_DEG = (0.0, 30.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)


def stress_direction_pairs():
    """Every ordered pair of the stress directions: ``(wi, wo)`` of shape ``(96^2, 3)``."""
    th, ph = np.meshgrid(np.radians(STRESS_THETAS_DEG), np.radians(STRESS_PHIS_DEG), indexing="ij")
    dirs = sph(th.ravel(), ph.ravel())
    dirs[th.ravel() == 0.5 * math.pi, 2] = 0.0  # exactly on the horizon (cos(pi/2) = 6e-17)
    n = len(dirs)
    return np.repeat(dirs, n, axis=0), np.tile(dirs, (n, 1))


def stress_roughness(anisotropic):
    """Roughness keywords of the stress grid: alpha = 0 exactly and 1e-4 ... 1; anisotropic:
    ratios up to 100 along either axis, several rotations (12 and 16 parameter sets)."""
    if not anisotropic:
        return [dict(alpha=float(a)) for a in (0.0, *np.logspace(-4, 0, 11))]
    pairs = [
        (0.0, 0.0), (1e-4, 1e-4), (1e-2, 1e-4), (1e-4, 1e-2), (1e-3, 1e-4), (1e-4, 1e-3),
        (1e-1, 1e-2), (1e-2, 1e-1), (1.0, 1e-2), (1e-2, 1.0), (1.0, 0.1), (0.1, 1.0),
        (0.5, 0.05), (0.3, 0.3), (1.0, 1.0), (1e-3, 0.1),
    ]
    rotations = (0.0, 0.7, -1.3, 0.5 * math.pi)
    return [
        dict(alpha_x=ax, alpha_y=ay, rotation=rotations[i % len(rotations)])
        for i, (ax, ay) in enumerate(pairs)
    ]


#: A covering set of configurations (running all 96 in two dtypes would take minutes): every
#: ndf x anisotropic pair meets a Smith and a Schlick-k masking, every masking appears twice,
#: every Fresnel at least twice, diffuse on and off. The ~50 other combinations reuse the
#: same component functions; tests/core/test_model.py runs all 96 for values and gradients.
STRESS_CONFIGS = [
    dict(ndf="ggx", anisotropic=False, masking="smith-correlated", fresnel="schlick",
         diffuse=True),
    dict(ndf="ggx", anisotropic=True, masking="smith-separable", fresnel="conductor",
         diffuse=False),
    dict(ndf="ggx", anisotropic=False, masking="schlick-ibl", fresnel="dielectric", diffuse=False),
    dict(ndf="ggx", anisotropic=True, masking="schlick-direct", fresnel="schlick", diffuse=True),
    dict(ndf="beckmann", anisotropic=False, masking="smith-separable", fresnel="conductor",
         diffuse=True),
    dict(ndf="beckmann", anisotropic=True, masking="smith-correlated", fresnel="dielectric",
         diffuse=False),
    dict(ndf="beckmann", anisotropic=False, masking="schlick-direct", fresnel="schlick",
         diffuse=False),
    dict(ndf="beckmann", anisotropic=True, masking="schlick-ibl", fresnel="conductor",
         diffuse=True),
]


#: Monochrome colours (one channel: the channels are the same code, unrolled, so one keeps
#: the compiled programs small). The dielectrics: one with total internal reflection.
STRESS_COLOURS = {
    "schlick": dict(f0=0.9, f90=0.95),
    "conductor": dict(eta=0.2, k=3.5),
    "dielectric": dict(eta=1.5),
}


def stacked_params(model, config, dtype):
    colours = dict(STRESS_COLOURS[config["fresnel"]])
    if config["fresnel"] == "dielectric" and config["anisotropic"]:
        colours["eta"] = 0.7  # TIR beyond 44 degrees
    if config["diffuse"]:
        colours["diffuse_albedo"] = 0.3
    sets = [
        model.params(dtype=dtype, **colours, **r) for r in stress_roughness(config["anisotropic"])
    ]
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *sets)


def checker(model):
    """``(outputs, run)``: values, per-point jacfwd and per-point grad over the grid, and a
    jitted reduction of them to all-finite flags and the largest value below the horizon."""

    def one(params, wi, wo):
        value = model.eval(params, wi, wo)
        jac = jax.jacfwd(lambda p: model.eval(p, wi, wo))(params)
        grad = jax.vmap(
            jax.grad(lambda p, a, b: jnp.sum(model.eval(p, a, b))), in_axes=(None, 0, 0)
        )(params, wi, wo)
        return value, jac, grad

    def outputs(stacked, wi, wo):
        return jax.vmap(one, in_axes=(0, None, None))(stacked, wi, wo)

    @jax.jit
    def run(stacked, wi, wo):
        value, jac, g_params = outputs(stacked, wi, wo)
        below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
        finite = {"value": jnp.all(jnp.isfinite(value))}
        finite.update({f"jacfwd[{k}]": jnp.all(jnp.isfinite(v)) for k, v in jac.items()})
        finite.update({f"grad[{k}]": jnp.all(jnp.isfinite(v)) for k, v in g_params.items()})
        below_max = jnp.max(jnp.abs(jnp.where(below[None, :, None], value, 0.0)))
        return finite, below_max, jnp.sum(below)

    return outputs, run


# ----------------------------------------------------------------------------- fresnel

def fresnel_complex(cos_i, n_complex):
    """Unpolarised reflectance from the Fresnel equations in complex arithmetic (numpy).

    Incident medium of index 1; ``n cos_t = sqrt(n^2 - sin^2)`` (principal branch, Re >= 0,
    Im >= 0 for an absorbing medium); ``rs = (cos_i - n cos_t) / (cos_i + n cos_t)``,
    ``rp = (n^2 cos_i - n cos_t) / (n^2 cos_i + n cos_t)``; ``R = (|rs|^2 + |rp|^2) / 2``
    (Born & Wolf, Principles of Optics, sec. 1.5.2 and 14.4.1).
    """
    cos_i = np.asarray(cos_i, dtype=np.complex128)
    n = np.asarray(n_complex, dtype=np.complex128)
    sin2 = 1.0 - cos_i * cos_i
    n_cos_t = np.sqrt(n * n - sin2)
    rs = (cos_i - n_cos_t) / (cos_i + n_cos_t)
    rp = (n * n * cos_i - n_cos_t) / (n * n * cos_i + n_cos_t)
    return 0.5 * (np.abs(rs) ** 2 + np.abs(rp) ** 2)


# ----------------------------------------------------------------------------- white furnace


#: Points per model.eval call of the furnace integrals: every rule size reuses one program.
EVAL_CHUNK = 16384


def _eval_in_chunks(model, params, wi, wo):
    n = len(wi)
    pad = (-n) % EVAL_CHUNK
    wi = np.concatenate([wi, np.broadcast_to([0.0, 0.0, 1.0], (pad, 3))])
    wo = np.concatenate([wo, np.broadcast_to([0.0, 0.0, 1.0], (pad, 3))])
    parts = [
        np.asarray(model.eval(params, wi[i : i + EVAL_CHUNK], wo[i : i + EVAL_CHUNK]))
        for i in range(0, len(wi), EVAL_CHUNK)
    ]
    return np.concatenate(parts)[:n]


def directional_albedo(model, params, wos, alpha_x, alpha_y=None, n=32):
    """``E(wo) = integral of f(wi, wo) cos(theta_i) dw_i`` over the upper hemisphere.

    Integrated over half vectors with the slope-space rule of :func:`slope_space_rule`
    (``wi = 2 (wo.h) h - wo``, ``dw_i = 4 (wo.h) dw_h``, Walter et al. 2007 eq. 14); the
    BRDF is the model's own ``eval`` (0 where ``wi`` is below the horizon). ``wos`` has shape
    ``(V, 3)``; returns ``(V, C)``.
    """
    wos = np.asarray(wos, dtype=np.float64)
    ay = alpha_x if alpha_y is None else alpha_y
    h, w = slope_space_rule(wos, alpha_x, ay, n)  # (V, P, 3), (V, P)
    wo_b = np.broadcast_to(wos[:, None, :], h.shape)
    dot = np.sum(wo_b * h, axis=-1)
    wi = 2.0 * dot[..., None] * h - wo_b
    f = _eval_in_chunks(model, params, wi.reshape(-1, 3), wo_b.reshape(-1, 3))
    f = f.reshape(h.shape[:-1] + (-1,))
    integrand = f * (np.maximum(wi[..., 2], 0.0) * 4.0 * dot * w)[..., None]
    return integrand.sum(axis=1)


def cli_in_process(argv, capsys):
    """``microfit.cli.main(argv)`` in this process, as a ``CompletedProcess`` (status, stdout,
    stderr; an argparse exit is its status)."""
    from microfit import cli

    try:
        status = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        status = exc.code
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(argv, status, out, err)


def require_module(name, install):
    """Import the optional test tool ``name`` or fail loudly (never skip): a missing renderer
    or validator must not make its tests vanish from the run. ``install`` is the command that
    installs it (the README's install line)."""
    import importlib

    import pytest

    try:
        return importlib.import_module(name)
    except ImportError as exc:
        pytest.fail(f"{name} is not installed ({exc}): {install}", pytrace=False)


# ----------------------------------------------------------------------------- import probe
#: The steps of the suite's one import probe, in order, each a statement run in one fresh
#: interpreter; the modules loaded are recorded after each (cumulatively, so "not loaded
#: after step k" holds for every step up to k).
IMPORT_PROBE_STEPS = (
    ("data_synth", "import data_synth"),
    ("microfit", "import microfit"),
    ("core", "import microfit.model, microfit.data, microfit.fitting"),
    ("lazy", "import microfit.fitting.posterior, microfit.plot"),
    ("api", "names = ('fit', 'fit_batch', 'FitResult', 'ConvergenceWarning', 'load_fit',\n"
            "         'Posterior', 'sample_posterior')\n"
            "assert all(callable(getattr(microfit, n)) for n in names)\n"
            "assert set(names) <= set(dir(microfit)) and set(names) <= set(microfit.__all__)\n"
            "from microfit import fit, load_fit\n"
            "assert microfit.fit is fit and callable(microfit.fit)"),
)


@lru_cache(maxsize=None)
def import_probe():
    """``{step: frozenset of modules loaded}`` after each of :data:`IMPORT_PROBE_STEPS`, from
    one fresh interpreter for the whole session (each interpreter costs a JAX import); a
    step that raised is recorded as ``{step: "error: ..."}`` in ``import_probe()["errors"]``."""
    import json
    import sys
    from pathlib import Path

    code = ["import json, sys, traceback", "out, errors = {}, {}"]
    for name, statement in IMPORT_PROBE_STEPS:
        code += ["try:", *("    " + line for line in statement.splitlines()),
                 "except Exception:", f"    errors[{name!r}] = traceback.format_exc()",
                 f"out[{name!r}] = sorted(sys.modules)"]
    code.append("print(json.dumps(dict(steps=out, errors=errors)))")
    proc = subprocess.run([sys.executable, "-c", "\n".join(code)], capture_output=True,
                          text=True, check=True, cwd=Path(__file__).resolve().parents[1])
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    probe = {name: frozenset(mods) for name, mods in doc["steps"].items()}
    probe["errors"] = doc["errors"]
    return probe


def loaded_packages(step, prefixes):
    """The modules among ``prefixes`` (a package and its submodules) that the import probe's
    ``step`` had loaded."""
    return sorted(m for m in import_probe()[step]
                  if any(m == p or m.startswith(p + ".") for p in prefixes))
