"""Many small least-squares problems at once: one texel per vmapped lane.

A spatially varying capture is a map of small tables (one per texel, a few dozen light/view
pairs each). A general solver in a while loop makes every lane wait for the slowest; a batched
LAPACK call per step is slow on small matrices (jax#1139). Here, for each lane:

1. **The affine colour basis.** With Schlick's Fresnel and a Lambertian lobe the BRDF is
   affine in F0 and the albedo, with the same basis in every channel (:func:`basis`: the
   model evaluated once per colour setting on one channel, from the directions'
   :func:`microfit.model.geometry`, computed once per call). Colour derivatives are the
   basis itself; only the roughness variables need a ``jvp``. (Multiple scattering is not
   affine in F0: those models use the general :func:`linearise`.)
2. **Grid start shared across texels.** A few roughness candidates (the same for every
   lane); for each, the colours in closed form and a logarithm-free proxy of the log loss;
   the best candidate per lane, refined by a parabola along log alpha, starts the solve.
3. **Levenberg-Marquardt steps in a** ``lax.while_loop`` **with a per-lane** ``done``
   **mask**, one linearisation each, until the lane converges or reaches its step cap; a
   step that raised the objective is taken back and the damping raised. A lane is done once
   its proposed step is below ``step_tol`` standard errors. A colour on its bound (0 or 1,
   the gradient pointing out) is held there, as the general engine holds an entry on its
   bound: the step and covariance are conditional on it (:func:`_held`).
   Anisotropic roughness is solved for in ``(ln alpha, d cos 2 phi, d sin 2 phi)``
   (:func:`free_names`), which has no singularity at isotropy, from a near-isotropic
   start: 8 steps converge 99.6 % of bench_maps' anisotropic texels, where 20 steps in
   ``(ln alpha_x, ln alpha_y, phi)`` from a grid of shapes converged 91 %.
4. **The normal equations solved through their structure.** The roughness variables couple
   to every channel, each colour parameter (``f0_c``, ``diffuse_c``) only to its own
   channel: ``J^T J`` is an arrow matrix whose colour part is block diagonal. The colour
   blocks (1 x 1 or 2 x 2) are eliminated per channel and the Schur complement (1 x 1 or
   3 x 3) is solved by an unrolled Cholesky on lane arrays: elementwise arithmetic, no LAPACK.
5. **Uncertainty and masks per lane:** Laplace covariance ``s^2 (J^T J)^{-1}`` with
   ``s^2 = rss / dof`` (:func:`_dof`: samples under the log floor count by ``y/(y+eps)``),
   the delta method to ``(alpha_x, alpha_y, rotation)``, the variance inflation factors
   (identifiability), the convergence mask and the objective.

On the machine side: on the CPU lanes run :data:`LANE_CHUNK` at a time (``lax.map`` over
chunks of vmapped lanes), so a step's per-sample intermediates stay in cache (the unchunked
program streamed ~300 KB per texel through memory); :func:`~microfit.solve.texels.run_lanes`
(:mod:`microfit.solve.texels`) splits a batch over the cores. The small dense algebra is
:mod:`microfit.solve.arrow`.

The residual is the log loss of :mod:`microfit.fitting.losses` (the maximum-likelihood loss of
multiplicative log-normal noise) with a floor of ``LOG_FLOOR`` times each texel's brightest
sample per channel.

References
----------
K. Levenberg, "A method for the solution of certain non-linear problems in least squares",
Q. Appl. Math. 2, 1944; D. W. Marquardt, SIAM J. Appl. Math. 11, 1963.
A. Przybylski et al., "Gpufit: An open-source toolkit for GPU-accelerated curve fitting",
Sci. Rep. 7, 2017 (many small fits in lanes, fixed-size normal equations).
D. A. Belsley, E. Kuh, R. E. Welsch, *Regression Diagnostics*, 1980 (variance inflation
factors as a collinearity diagnostic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..model import Model, geometry
from .arrow import Normal, inverse_parts, solve_arrow
from .constants import LANE_ALPHA_MIN, LANE_ALPHAS, LOG_FLOOR, floor_eps, wrap_rotation
from .logloss import log_residual, log_term
from .verdict import step_rule, step_tolerance

__all__ = ["SolverConfig", "TexelFit", "free_names", "to_params", "basis", "linearise",
           "fit_lanes", "fit_lanes_impl", "LOG_FLOOR", "LANE_CHUNK"]

#: Lanes vmapped together inside the solver program (a chunk's intermediates stay in cache).
LANE_CHUNK = 128



#: The "isotropic" anisotropic start: ``d = ln(alpha_x / alpha_y) / 2`` of this (not 0, where
#: the derivatives along the anisotropy vector vanish through the polar map).
ISOTROPIC_START = 0.02

#: Largest damping of a step that may count as converged (a Gauss-Newton step within ~10 %).
NEAR_GN_DAMPING = 0.1

#: Default step cap by ``(ndf, anisotropic)``: each lane runs until it converges or reaches
#: it (a fixed count of 7 left 2 of 256 issue-22 tables unconverged, 12 steps were needed;
#: Beckmann's exponential tail converges slower: 98 % in 14 steps isotropic, 83 % in 20
#: anisotropic). The lanes of a chunk run as long as its slowest: most chunks stop far
#: below the cap.
DEFAULT_STEPS = {("ggx", False): 30, ("ggx", True): 30, ("beckmann", False): 40,
                 ("beckmann", True): 40}

#: Steps of the first pass, in which every lane takes part (:func:`fit_lanes_impl`): the step
#: counts that finish ~99 % of GGX lanes on bench_maps' tables (the fixed counts of before).
FIRST_PASS_STEPS = {("ggx", False): 7, ("ggx", True): 8, ("beckmann", False): 14,
                    ("beckmann", True): 20}

#: Share of the lanes the second pass takes (the lanes not done after the first).
STRAGGLER_SHARE = 1.0 / 8.0

#: Largest change of a shared variable in one step (log alpha: a factor e; rotation: rad).
MAX_STEP = 0.5

#: Bounds of the solver variables (log alpha; colours in [0, 1]).
LOG_ALPHA_BOUNDS = (math.log(LANE_ALPHA_MIN), 0.0)

#: A texel is identifiable when every variance inflation factor of its equilibrated
#: ``J^T J`` is below this, every log-roughness variable has a standard error below
#: ``MAX_LOG_ALPHA_SE`` (alpha known within a factor of e) ...
MAX_VIF = 1e6
MAX_LOG_ALPHA_SE = 1.0

#: ... every colour parameter a standard error below this (half its range [0, 1]) ...
MAX_COLOUR_SE = 0.5

#: ... and the rotation (anisotropic models) a standard error below this (radians).
MAX_ROTATION_SE = 0.25


@dataclass(frozen=True)
class SolverConfig:
    """Static settings of :func:`fit_texels` (hashable: one compiled program each).

    Parameters
    ----------
    model : microfit.Model
        GGX or Beckmann, isotropic or anisotropic, Schlick Fresnel, with or without diffuse.
    steps : int, optional
        The step cap: each lane runs Levenberg-Marquardt steps until it converges or has
        taken this many; default ``DEFAULT_STEPS`` of the model kind (GGX 30, Beckmann 40).
    step_tol : float
        A lane has converged when its Gauss-Newton step is below ``step_tol`` standard errors
        in every variable.
    dtype : {"float32", "float64"}
    """

    model: Model = Model()
    steps: int | None = None
    step_tol: float = 0.01
    dtype: str = "float32"

    def __post_init__(self):
        m = self.model
        if m.fresnel != "schlick":
            raise ValueError(f"fit-maps supports fresnel='schlick' only, got {m.fresnel!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.steps is None:
            object.__setattr__(self, "steps", DEFAULT_STEPS[m.ndf, bool(m.anisotropic)])
        if int(self.steps) < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps!r}")


def free_names(model):
    """``(shared, colour)`` names of the fitted variables of ``model``.

    ``shared`` act on every channel: ``log_alpha`` (isotropic), or for anisotropic models
    ``log_alpha = (ln alpha_x + ln alpha_y) / 2`` and the anisotropy vector
    ``(aniso_u, aniso_v) = d (cos 2 phi, sin 2 phi)`` with ``d = ln(alpha_x / alpha_y) / 2``
    and ``phi`` the rotation (:func:`to_params`). Unlike ``(alpha_x, alpha_y, rotation)``
    these have no singularity at isotropy, where the rotation is undefined and Gauss-Newton
    crawls. Each ``colour`` entry has one value per channel, each acting on its own.
    """
    shared = ("log_alpha", "aniso_u", "aniso_v") if model.anisotropic else ("log_alpha",)
    colour = ("f0", "diffuse_albedo") if model.diffuse else ("f0",)
    return shared, colour


class TexelFit(NamedTuple):
    """Per-texel results of :func:`fit_texels` (leading axis: texels).

    ``params`` and ``stderr`` map the model's parameter names (``alpha`` or ``alpha_x``,
    ``alpha_y``, ``rotation``; ``f0``; ``diffuse_albedo``) to ``(T,)`` or ``(T, C)`` arrays.
    ``objective`` is the sum of squared log residuals, ``dof`` the effective residual count
    (samples under the log floor count by ``y / (y + eps)``) minus the free-parameter count,
    ``converged`` / ``identifiable`` the masks, ``max_vif`` the largest
    variance inflation factor of the equilibrated ``J^T J`` (1 = orthogonal parameters).
    """

    params: dict
    stderr: dict
    objective: jax.Array
    dof: jax.Array
    converged: jax.Array
    identifiable: jax.Array
    max_vif: jax.Array
    steps: jax.Array
    """Levenberg-Marquardt steps the lane took (at most ``SolverConfig.steps``)."""


# ---------------------------------------------------------------------- the model per lane
def _polar(u, v):
    """``d = |(u, v)|`` and ``phi = atan2(v, u) / 2`` (0 at the origin, finite derivatives)."""
    r2 = u * u + v * v
    ok = r2 > jnp.finfo(r2.dtype).tiny
    d = jnp.sqrt(jnp.where(ok, r2, 1.0))
    return jnp.where(ok, d, 0.0), jnp.where(ok, 0.5 * jnp.arctan2(v, jnp.where(ok, u, 1.0)), 0.0)


def to_params(model, shared, colour):
    """Model parameters from the solver variables of one lane."""
    if model.anisotropic:
        d, rot = _polar(shared[1], shared[2])
        out = {"alpha_x": jnp.exp(shared[0] + d), "alpha_y": jnp.exp(shared[0] - d),
               "rotation": rot}
    else:
        out = {"alpha": jnp.exp(shared[0])}
    out.update(colour)
    return out


def _colour_settings(names, dtype):
    """Colour rows of the affine basis: all zero, then each colour parameter 1 alone."""
    k = len(names)
    return jnp.concatenate([jnp.zeros((1, k), dtype), jnp.eye(k, dtype=dtype)])


def basis(model, shared, geo):
    """The affine colour basis of one lane: ``(k + 1, M)`` single-channel values.

    With Schlick's Fresnel and a Lambertian lobe (no multiple scattering) each channel is
    ``f_c = b_0 + sum_k colour_kc b_k``, the same ``b`` in every channel; ``b_0`` is the
    model at zero colour and ``b_k`` its change when colour ``k`` is 1 (exact for an
    affine map; both from :meth:`microfit.Model.traced_eval_geometry`).
    """
    names = free_names(model)[1]
    rows = _colour_settings(names, shared.dtype)

    def one(values):
        col = {n: values[i:i + 1] for i, n in enumerate(names)}
        return model.traced_eval_geometry(to_params(model, shared, col), geo)[0]

    v = jax.vmap(one)(rows)
    return jnp.concatenate([v[:1], v[1:] - v[:1]])


def linearise(model, shared, colour, geo):
    """BRDF values ``(M, C)`` and directional derivatives ``(s + k, M, C)`` of one lane.

    One derivative per shared variable, then one per colour parameter with the tangent 1 in
    every channel (channel ``c`` depends only on its own colour value, so that column holds
    ``df_c / dcolour_c`` of every channel at once). ``geo`` is :func:`microfit.model.geometry`.
    """
    s = shared.shape[0]
    names = free_names(model)[1]

    def f(sh, col):
        return jnp.stack(model.traced_eval_geometry(to_params(model, sh, col), geo), axis=-1)

    zero_s = jnp.zeros_like(shared)
    zero_c = {n: jnp.zeros_like(v) for n, v in colour.items()}
    tan_sh = jnp.stack([zero_s.at[i].set(1.0) for i in range(s)] + [zero_s] * len(names))
    tan_col = {n: jnp.stack([zero_c[n]] * s + [jnp.ones_like(colour[n]) if m == n else zero_c[n]
                                                 for m in names]) for n in names}
    primal = f(shared, colour)
    jac = jax.vmap(lambda ts, tc: jax.jvp(f, (shared, colour), (ts, tc))[1])(tan_sh, tan_col)
    return primal, jac


def _channel_columns(model, shared, colour, geo):
    """Per channel: the values ``f_c`` (M,) and the derivative columns ``[df_c/dshared_i,
    df_c/dcolour_k]`` (lists of (M,) arrays)."""
    names = free_names(model)[1]
    n_ch = colour[names[0]].shape[0]
    s = shared.shape[0]
    if model.multiscatter:  # not affine in the colours: the general linearisation
        f, jac = linearise(model, shared, colour, geo)
        return [(f[:, c], [jac[i, :, c] for i in range(s + len(names))]) for c in range(n_ch)]
    fn = partial(basis, model, geo=geo)
    tangents = jnp.eye(s, dtype=shared.dtype)
    b, db = jax.vmap(lambda t: jax.jvp(fn, (shared,), (t,)), out_axes=(None, 0))(tangents)
    out = []
    for c in range(n_ch):
        cv = [colour[n][c] for n in names]
        fc = b[0] + sum(v * b[k + 1] for k, v in enumerate(cv))
        cols = [db[i, 0] + sum(v * db[i, k + 1] for k, v in enumerate(cv)) for i in range(s)]
        out.append((fc, cols + [b[k + 1] for k in range(len(names))]))
    return out


def _normal_terms(model, shared, colour, lane):
    """Residuals and arrow-structured normal equations of the log loss for one lane."""
    s = shared.shape[0]
    n_col = len(colour)
    rss = 0.0
    a = [[0.0] * s for _ in range(s)]
    bs, ds, gs, gcs = [], [], [0.0] * s, []
    for c, (fc, jac) in enumerate(_channel_columns(model, shared, colour, lane.geo)):
        inv = lane.weight[c] / (fc + lane.eps[c])  # d log(f + eps) / df, times the weight
        r = log_residual(fc, lane.term[c], lane.eps[c]) * lane.weight[c]
        cols = [d * inv for d in jac]
        rss = rss + jnp.sum(r * r)
        for i in range(s):
            gs[i] = gs[i] + jnp.sum(cols[i] * r)
            for j in range(i + 1):
                a[i][j] = a[i][j] + jnp.sum(cols[i] * cols[j])
        bs.append([[jnp.sum(cols[i] * cols[s + m]) for m in range(n_col)] for i in range(s)])
        ds.append([[jnp.sum(cols[s + i] * cols[s + j]) for j in range(n_col)]
                   for i in range(n_col)])
        gcs.append([jnp.sum(cols[s + m] * r) for m in range(n_col)])
    for i in range(s):
        for j in range(i + 1, s):
            a[i][j] = a[j][i]
    return rss, Normal(a, bs, ds, gs, gcs)


class _Lane(NamedTuple):
    """Data of one texel: ``geo = (wi, wo)``, the log data ``term`` (C, M), the per-sample
    ``weight`` (C, M; 0 for dropped samples), the log floor ``eps`` (C,)."""

    geo: tuple
    term: jax.Array
    weight: jax.Array
    eps: jax.Array


def _take_step(model, shared, colour, d_sh, d_col):
    """Apply a step: at most ``MAX_STEP`` per shared variable, projected onto the bounds
    (anisotropic: both ``ln alpha_x`` and ``ln alpha_y`` within them, by shortening the
    anisotropy vector)."""
    lo, hi = LOG_ALPHA_BOUNDS
    shared = shared + jnp.clip(jnp.nan_to_num(d_sh), -MAX_STEP, MAX_STEP)
    m = jnp.clip(shared[0], lo, hi)
    if model.anisotropic:
        d, _ = _polar(shared[1], shared[2])
        room = jnp.minimum(m - lo, hi - m)
        scale = jnp.where(d > room, room / jnp.where(d > 0, d, 1.0), 1.0)
        shared = jnp.stack([m, shared[1] * scale, shared[2] * scale])
    else:
        shared = m[None]
    return shared, {n: jnp.clip(colour[n] + jnp.nan_to_num(d_col[n]), 0.0, 1.0)
                    for n in colour}


def _grid_candidates(model, dtype):
    """The shared grid start, shape ``(len(LANE_ALPHAS), s)``: near-isotropic for anisotropic
    models too (in the solver's variables the anisotropy grows from there without a
    singularity; a grid of shapes and rotations converged fewer lanes, 97 % against 99 %
    in 6 steps on bench_maps' anisotropic texels)."""
    extra = [ISOTROPIC_START, 0.0] if model.anisotropic else []
    return jnp.asarray([[math.log(a)] + extra for a in LANE_ALPHAS], dtype)


def _refine_scale(cands, objs, best):
    """Parabolic refinement of the best grid point along the roughness scale: through it and
    its two neighbours, a parabola in ``log alpha`` of ``log objective``; its vertex, kept
    within the neighbours, replaces the candidate's (mean) log alpha."""
    n = cands.shape[0]
    lo = jnp.clip(best - 1, 0, n - 3)
    x = cands[:, 0]
    xs = jax.lax.dynamic_slice_in_dim(x, lo, 3)
    o = jnp.log(jnp.maximum(jax.lax.dynamic_slice_in_dim(objs, lo, 3),
                            jnp.finfo(cands.dtype).tiny))
    d1 = (o[1] - o[0]) / (xs[1] - xs[0])
    d2 = (o[2] - o[1]) / (xs[2] - xs[1])
    curv = (d2 - d1) / (xs[2] - xs[0])
    vertex = 0.5 * (xs[0] + xs[1]) - d1 / jnp.where(curv > 0, 2.0 * curv, 1.0)
    vertex = jnp.where(curv > 0, vertex, x[best])  # no minimum inside: keep the best point
    return cands[best].at[0].set(jnp.clip(jnp.nan_to_num(vertex, nan=x[best]), xs[0], xs[2]))


def _colour_start(model, shared, lane, y, n_ch):
    """Closed-form colours for one roughness candidate, and their objective.

    The colours minimise the relative squared error ``sum w (y - f)^2 / y^2`` per channel
    (close to the log loss, and linear in the colours: the model is affine in them, see
    :func:`basis`), clipped to [0, 1]; the objective approximates the log loss there.
    """
    names = free_names(model)[1]
    dtype = shared.dtype
    tiny = jnp.finfo(dtype).tiny
    b = basis(model, shared, lane.geo)
    colours = {n: [] for n in names}
    obj = 0.0
    for c in range(n_ch):
        yc = y[c]
        w = lane.weight[c] / jnp.maximum(yc, lane.eps[c]) ** 2
        t = yc - b[0]
        if len(names) == 1:
            sol = [jnp.sum(w * b[1] * t) / jnp.maximum(jnp.sum(w * b[1] ** 2), tiny)]
        else:
            m11, m22 = jnp.sum(w * b[1] ** 2), jnp.sum(w * b[2] ** 2)
            m12 = jnp.sum(w * b[1] * b[2])
            r1, r2 = jnp.sum(w * b[1] * t), jnp.sum(w * b[2] * t)
            det = jnp.maximum(m11 * m22 - m12 * m12, tiny)
            sol = [(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det]
        sol = [jnp.clip(jnp.nan_to_num(v, nan=0.5), 0.0, 1.0) for v in sol]
        fc = b[0] + sum(v * bk for v, bk in zip(sol, b[1:]))
        # 2 (f - y) / (f + y): log(f / y) to third order, symmetric, and without a logarithm
        # (the relative error alone favours too-narrow lobes: it never exceeds 1 below y).
        r = 2.0 * (fc - yc) / (fc + yc + 2.0 * lane.eps[c])
        obj = obj + jnp.sum(lane.weight[c] * r * r)
        for n, v in zip(names, sol):
            colours[n].append(v)
    return {n: jnp.stack(v) for n, v in colours.items()}, obj


def _gn_small(nrm, var, s2, tol):
    """The convergence rule of every entry point (:func:`microfit.solve.verdict.step_rule`)
    on the undamped Gauss-Newton step (``var``: the diagonal of ``N^{-1}``,
    :func:`~.arrow.inverse_parts`; float32 lanes at :func:`~.verdict.step_tolerance`)."""
    st_s, st_c = solve_arrow(nrm, jnp.zeros_like(s2))
    var_s, var_c = var
    step = jnp.stack(list(st_s) + [d for dc in st_c for d in dc])
    sd = jnp.sqrt(jnp.maximum(s2 * jnp.stack(list(var_s) + [v for vc in var_c for v in vc]),
                              0.0))
    ok, _, _ = step_rule(step, sd, jnp.zeros_like(step), jnp.zeros(step.shape, bool),
                         step_tolerance(tol, s2.dtype), s2.dtype, xp=jnp)
    return ok


def _step_small(st_s, st_c, nrm, s2, tol):
    """In-loop test: the step just taken, in units of each variable's conditional standard
    error ``s / sqrt(N_ii)`` (smaller than its marginal one, so the test is the stricter)."""
    ok = jnp.asarray(True)
    for i, d in enumerate(st_s):
        ok &= d * d * nrm.A[i][i] <= tol**2 * s2
    for dc, dd in zip(st_c, nrm.D):
        for i, d in enumerate(dc):
            ok &= d * d * dd[i][i] <= tol**2 * s2
    return ok


def _held(colour, nrm, names):
    """Per channel and colour parameter: held on its bound (at 0 or 1 with the gradient
    pointing out of [0, 1]), as the general engine holds an entry on its bound
    (:mod:`microfit.solve.verdict`): the step and the covariance are conditional on it."""
    n_ch = len(nrm.D)
    out = []
    for c in range(n_ch):
        row = []
        for m, n in enumerate(names):
            v, g = colour[n][c], nrm.gc[c][m]
            row.append(((v >= 1.0) & (g < 0)) | ((v <= 0.0) & (g > 0)))
        out.append(row)
    return out


def _hold(nrm, held):
    """The normal equations with the ``held`` colour entries removed (unit diagonal, no
    coupling, zero gradient: their step is 0, the others' conditional on them)."""
    s = len(nrm.A)
    B, D, gc = [], [], []
    for c, (b, d, g) in enumerate(zip(nrm.B, nrm.D, nrm.gc)):
        h = held[c]
        k = len(d)
        B.append([[jnp.where(h[m], 0.0, b[i][m]) for m in range(k)] for i in range(s)])
        D.append([[jnp.where(h[i] | h[j], 1.0 if i == j else 0.0, d[i][j]) for j in range(k)]
                  for i in range(k)])
        gc.append([jnp.where(h[m], 0.0, g[m]) for m in range(k)])
    return Normal(nrm.A, B, D, nrm.gs, gc)


def _normal_terms_shape(shared, n_ch, n_col, dtype):
    """A zero :class:`Normal` of the right structure (the scan's first carry)."""
    z = jnp.zeros((), dtype)
    s = shared.shape[0]
    return Normal([[z] * s for _ in range(s)], [[[z] * n_col for _ in range(s)]] * n_ch,
                   [[[z] * n_col for _ in range(n_col)]] * n_ch, [z] * s,
                   [[z] * n_col] * n_ch)


def _flat(sh_step, col_step, names):
    return sh_step, {n: jnp.stack([col_step[c][m] for c in range(len(col_step))])
                     for m, n in enumerate(names)}


class _State(NamedTuple):
    """Levenberg-Marquardt state of one lane: the accepted point (``shared``, ``colour``,
    its ``rss`` and normal equations ``nrm``), the pending candidate, the damping, ``done``."""

    shared: jax.Array
    colour: dict
    rss: jax.Array
    nrm: Normal
    cand_shared: jax.Array
    cand_colour: dict
    lam: jax.Array
    done: jax.Array
    steps: jax.Array


def _lane(y, weight, geo):
    """The log data and floor of one texel (``y``, ``weight``: (C, M))."""
    peak = jnp.max(jnp.where(weight > 0, y, 0.0), axis=1)
    # (at least the smallest normal number: a texel whose samples all underflow must not
    # get a floor that XLA:CPU flushes to zero, and 0 / 0 in its degrees of freedom)
    eps = floor_eps(peak, jnp)
    ypos = jnp.where(weight > 0, jnp.maximum(y, 0.0), 1.0)
    return _Lane(geo, log_term(ypos, eps[:, None]), weight, eps), ypos


def _dof(model, lane, ypos):
    """Effective residual degrees of freedom: ``sum w^2 - p`` with ``w = y / (y + eps)``.

    A residual under the log floor is zero whatever the noise, so it counts by ``w``, as in
    :mod:`microfit.solve.verdict` (Beckmann's exponential tail at small alpha puts most
    random light/view pairs under the floor; counting them whole shrank every standard
    error, 67 % of z-scores within 2 instead of 95 %). May be below 1 (nothing left to
    estimate the noise from): :func:`_finish` then marks the texel unidentifiable.
    """
    n_free = len(free_names(model)[0]) + len(free_names(model)[1]) * lane.term.shape[0]
    w = jnp.where(lane.weight > 0, ypos / (ypos + lane.eps[:, None]), 0.0)
    return jnp.sum(w * w) - n_free


def _start(y, weight, geo, cands, *, config):
    """The start of one texel: its :class:`_State` at the refined grid point, its log data
    ``(term, weight, eps)`` and its raw effective degrees of freedom."""
    model = config.model
    dtype = y.dtype
    names = free_names(model)[1]
    n_ch = y.shape[0]
    lane, ypos = _lane(y, weight, geo)
    # The shared grid: closed-form colours per candidate, the best candidate per lane,
    # refined along the roughness scale.
    _, objs = jax.vmap(lambda sh: _colour_start(model, sh, lane, ypos, n_ch))(cands)
    objs = jnp.nan_to_num(objs, nan=jnp.inf)
    shared0 = _refine_scale(cands, objs, jnp.argmin(objs))
    colour0, _ = _colour_start(model, shared0, lane, ypos, n_ch)
    zeros = jax.tree_util.tree_map(jnp.zeros_like,
                                   _normal_terms_shape(shared0, n_ch, len(names), dtype))
    state = _State(shared0, colour0, jnp.asarray(jnp.inf, dtype), zeros, shared0, colour0,
                   jnp.asarray(1e-3, dtype), jnp.asarray(False), jnp.asarray(0, jnp.int32))
    return state, (lane.term, lane.weight, lane.eps), _dof(model, lane, ypos)


def _iterate(state, data, geo, dof_raw, cap, *, config):
    """Levenberg-Marquardt from ``state`` until the lane is done or has taken ``cap`` steps,
    one linearisation each: a step evaluates the pending candidate, keeps it if the
    objective did not rise (else takes it back and raises the damping), and proposes the
    next one. A lane whose proposed step from an accepted point is nearly undamped and below
    step_tol standard errors is done (a heavily damped step is short away from the optimum).
    Vmapped, a finished lane is frozen while the others go on."""
    model = config.model
    names = free_names(model)[1]
    lane = _Lane(geo, *data)
    dof = jnp.maximum(dof_raw, 1.0)

    def step(st):
        rss_new, nrm_new = _normal_terms(model, st.cand_shared, st.cand_colour, lane)
        first = ~jnp.isfinite(st.rss)
        better = (rss_new <= st.rss) & jnp.isfinite(rss_new) & ~st.done
        pick = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(better, a, b), new, old)
        shared, colour, nrm = pick((st.cand_shared, st.cand_colour, nrm_new),
                                   (st.shared, st.colour, st.nrm))
        rss = jnp.where(better, rss_new, st.rss)
        lam = jnp.where(st.done | first, st.lam, jnp.where(better, st.lam * 0.3, st.lam * 8.0))
        held = _hold(nrm, _held(colour, nrm, names))
        st_s, st_c = solve_arrow(held, lam)
        small = _step_small(st_s, st_c, held, rss / dof, config.step_tol)
        done = st.done | (better & small & (lam <= NEAR_GN_DAMPING)) | (lam > 1e8)
        d_sh, d_col = _flat(jnp.stack(st_s), st_c, names)
        cand_sh, cand_col = _take_step(model, shared, colour, d_sh, d_col)
        return _State(shared, colour, rss, nrm, cand_sh, cand_col, lam, done, st.steps + 1)

    # (the first pass only evaluates the start: cap + 1 passes)
    return jax.lax.while_loop(lambda st: ~st.done & (st.steps <= cap), step, state)


def _first_pass(y, weight, geo, cands, *, config):
    """Start and first-pass steps of one texel (vmapped over lanes by :func:`fit_lanes`)."""
    state, data, dof_raw = _start(y, weight, geo, cands, config=config)
    cap = min(FIRST_PASS_STEPS[config.model.ndf, bool(config.model.anisotropic)],
              int(config.steps))
    return _iterate(state, data, geo, dof_raw, cap, config=config), data, dof_raw


def _result(state, dof_raw, *, config):
    """The :class:`TexelFit` of one lane at its last accepted point."""
    out = _finish(config.model, state, jnp.maximum(dof_raw, 1.0), config.step_tol)
    return out._replace(identifiable=out.identifiable & (dof_raw >= 1.0))


def _finish(model, state, dof, step_tol):
    """Parameters, standard errors and masks of a lane at its last accepted point."""
    names = free_names(model)[1]
    held = _held(state.colour, state.nrm, names)
    nrm, rss = _hold(state.nrm, held), state.rss
    n_ch = len(nrm.D)
    s2 = rss / dof
    var_s, var_c, shared_inv = inverse_parts(nrm)
    converged = _gn_small(nrm, (var_s, var_c), s2, step_tol) & jnp.isfinite(rss)
    # Variance inflation factors of the equilibrated matrix E N E (E = diag N^-1/2):
    # (E N E)^-1_ii = N_ii (N^-1)_ii.
    vifs = jnp.stack([v * nrm.A[i][i] for i, v in enumerate(var_s)]
                     + [v * d[i][i] for vc, d in zip(var_c, nrm.D) for i, v in enumerate(vc)])
    max_vif = jnp.max(jnp.where(jnp.isfinite(vifs) & (vifs > 0), vifs, jnp.inf))
    held_c = {n: jnp.stack([held[c][m] for c in range(n_ch)]) for m, n in enumerate(names)}
    se_c = {n: jnp.where(held_c[n], jnp.nan,
                         jnp.sqrt(s2 * jnp.stack([var_c[c][m] for c in range(n_ch)])))
            for m, n in enumerate(names)}
    params = to_params(model, state.shared, state.colour)
    stderr = dict(se_c)
    if model.anisotropic:
        # (ln alpha_x, ln alpha_y, rotation) from (m, u, v): the delta method with the
        # whole shared block of the covariance (u, v are correlated through the rotation).
        d, _ = _polar(state.shared[1], state.shared[2])
        safe = jnp.where(d > 0, d, 1.0)
        c, s = state.shared[1] / safe, state.shared[2] / safe
        rows = ((1.0, c, s), (1.0, -c, -s), (0.0, -s / (2 * safe), c / (2 * safe)))
        var_t = [sum(r[i] * shared_inv[i][j] * r[j] for i in range(3) for j in range(3))
                 for r in rows]
        se_t = [jnp.sqrt(s2 * v) for v in var_t]
        se_log = jnp.stack(se_t[:2])
        stderr.update(alpha_x=params["alpha_x"] * se_t[0], alpha_y=params["alpha_y"] * se_t[1],
                      rotation=jnp.where(d > 0, se_t[2], jnp.inf))
        params["rotation"] = wrap_rotation(params["rotation"], jnp)
    else:
        se_log = jnp.sqrt(s2 * jnp.stack(var_s))
        stderr["alpha"] = params["alpha"] * se_log[0]
    identifiable = (max_vif < MAX_VIF) & jnp.all(se_log < MAX_LOG_ALPHA_SE)
    identifiable &= jnp.all(jnp.isfinite(se_log))
    for n, v in se_c.items():
        identifiable &= jnp.all((v < MAX_COLOUR_SE) | held_c[n])
    if model.anisotropic:  # a near-isotropic texel leaves the rotation undetermined
        identifiable &= stderr["rotation"] < MAX_ROTATION_SE
    return TexelFit(params, stderr, rss, dof, converged, identifiable, max_vif, state.steps)


def fit_lanes_impl(y, weight, wi, wo, *, config, shared_geometry):
    """``y``, ``weight``: (T, C, M); ``wi``, ``wo``: (M, 3) shared or (T, M, 3) per texel.

    Two passes. Every lane runs until it is done or has taken ``FIRST_PASS_STEPS`` (the
    step count that finishes ~99 % of lanes); then the lanes not done, gathered into
    ``ceil(T * STRAGGLER_SHARE)`` lanes, go on to the cap ``config.steps``. The lanes of a
    chunk run as long as the slowest of them, so a few slow lanes spread over every chunk
    would hold all of them; gathered, they hold only each other (a lane beyond that share
    keeps its first-pass state and its verdict). On the CPU lanes run ``LANE_CHUNK`` at a
    time (``lax.map`` over chunks of vmapped lanes), so a step's per-sample intermediates
    stay in cache instead of streaming through memory.
    """
    dtype = y.dtype
    t = y.shape[0]
    cands = _grid_candidates(config.model, dtype)
    geo = geometry(wi, wo, dtype)  # once, not once per step
    # (an accelerator runs every lane at once: chunks would only serialise its work)
    cpu = jax.default_backend() == "cpu"
    chunk = min(LANE_CHUNK, t) if cpu else t
    first = partial(_first_pass, config=config)
    if shared_geometry:
        state, data, dof_raw = jax.lax.map(lambda a: first(a[0], a[1], geo, cands), (y, weight),
                                           batch_size=chunk)
    else:
        state, data, dof_raw = jax.lax.map(lambda a: first(a[0], a[1], a[2], cands),
                                           (y, weight, geo), batch_size=chunk)
    k = min(t, max(1, math.ceil(t * STRAGGLER_SHARE)))
    idx = jnp.nonzero(~state.done, size=k, fill_value=t)[0]  # t: no lane (dropped below)
    safe = jnp.minimum(idx, t - 1)
    take = lambda tree: jax.tree_util.tree_map(lambda x: x[safe], tree)  # noqa: E731
    more = partial(_iterate, cap=int(config.steps), config=config)
    sub_chunk = min(LANE_CHUNK, k) if cpu else k
    if shared_geometry:
        sub = jax.lax.map(lambda a: more(a[0], a[1], geo, a[2]),
                          (take(state), take(data), take(dof_raw)), batch_size=sub_chunk)
    else:
        sub = jax.lax.map(lambda a: more(a[0], a[1], a[2], a[3]),
                          (take(state), take(data), take(geo), take(dof_raw)),
                          batch_size=sub_chunk)
    state = jax.tree_util.tree_map(lambda full, part: full.at[idx].set(part, mode="drop"),
                                   state, sub)
    return jax.lax.map(lambda a: _result(a[0], a[1], config=config), (state, dof_raw),
                       batch_size=chunk)


fit_lanes = jax.jit(fit_lanes_impl, static_argnames=("config", "shared_geometry"))
