"""Many small least-squares problems at once: one texel per vmapped lane.

A spatially varying capture is a map of small tables (one per texel, a few dozen light/view
pairs each). A general solver in a while loop makes every lane wait for the slowest; a batched
LAPACK call per step is slow on small matrices (jax#1139). Here, for each lane:

1. **Grid start shared across texels.** A few roughness candidates (the same for every lane);
   for each, the colour parameters follow in closed form, because the Schlick/Lambert BRDF is
   affine in F0 and in the diffuse albedo (its basis comes from the model's own Jacobian at
   zero colour, so no formula is repeated here). The best candidate per lane starts the solve.
2. **A fixed number of Levenberg-Marquardt steps in** ``lax.scan``. Each step linearises the
   model once (one batched ``jvp`` through :meth:`microfit.Model.eval`); a step that raised
   the objective is taken back and the damping raised. A per-lane mask freezes a lane once its
   Gauss-Newton step is below ``step_tol`` standard errors, so nothing waits in a while loop.
3. **The normal equations solved through their structure.** Roughness (``alpha`` or
   ``alpha_x, alpha_y, rotation``) couples to every channel, each colour parameter (``f0_c``,
   ``diffuse_c``) only to its own channel: ``J^T J`` is an arrow matrix whose colour part is
   block diagonal. The colour blocks (1 x 1 or 2 x 2) are eliminated per channel and the
   Schur complement (1 x 1 or 3 x 3) is solved by an unrolled Cholesky on lane arrays: pure
   elementwise arithmetic, no LAPACK call.
4. **Uncertainty and masks per lane:** Laplace covariance ``s^2 (J^T J)^{-1}`` with
   ``s^2 = rss / (n - p)`` (stderr maps), the variance inflation factors of the equilibrated
   ``J^T J`` (identifiability), the convergence mask and the objective.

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
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..fitting.losses import residual_from_term
from ..model import Model

__all__ = ["SolverConfig", "TexelFit", "fit_texels", "free_names", "to_params", "LOG_FLOOR",
           "Normal", "solve_arrow", "inverse_diag", "linearise"]

#: Log floor relative to each texel's brightest sample per channel (as in :func:`microfit.fit`).
LOG_FLOOR = 1e-6

#: Roughness values of the shared grid start.
GRID_ALPHAS = (0.01, 0.03, 0.08, 0.2, 0.5)

#: Anisotropic grid shapes ``(alpha_x / alpha_y, rotation)`` added to each grid alpha.
GRID_SHAPES = ((1.0, 0.0), (3.0, 0.0), (3.0, math.pi / 4), (3.0, math.pi / 2),
               (3.0, -math.pi / 4))

#: Largest damping of a step that may count as converged (a Gauss-Newton step within ~10 %).
NEAR_GN_DAMPING = 0.1

#: Default step count: isotropic, anisotropic (the rotation needs more; see bench_maps).
DEFAULT_STEPS = {False: 10, True: 20}

#: Largest change of a shared variable in one step (log alpha: a factor e; rotation: rad).
MAX_STEP = 0.5

#: Bounds of the solver variables (log alpha; colours in [0, 1]).
LOG_ALPHA_BOUNDS = (math.log(1e-3), 0.0)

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
        Levenberg-Marquardt steps run for every lane (converged lanes are frozen); default
        ``DEFAULT_STEPS`` of the model kind (isotropic 10, anisotropic 20).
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
            object.__setattr__(self, "steps", DEFAULT_STEPS[bool(m.anisotropic)])
        if int(self.steps) < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps!r}")


def free_names(model):
    """``(shared, colour)`` names of the fitted variables of ``model``.

    ``shared`` act on every channel (``log_alpha``, or ``log_alpha_x``, ``log_alpha_y``,
    ``rotation``); each ``colour`` entry has one value per channel, each acting on its own.
    """
    shared = ("log_alpha_x", "log_alpha_y", "rotation") if model.anisotropic else ("log_alpha",)
    colour = ("f0", "diffuse_albedo") if model.diffuse else ("f0",)
    return shared, colour


class TexelFit(NamedTuple):
    """Per-texel results of :func:`fit_texels` (leading axis: texels).

    ``params`` and ``stderr`` map the model's parameter names (``alpha`` or ``alpha_x``,
    ``alpha_y``, ``rotation``; ``f0``; ``diffuse_albedo``) to ``(T,)`` or ``(T, C)`` arrays.
    ``objective`` is the sum of squared log residuals, ``dof`` the residual count minus the
    free-parameter count, ``converged`` / ``identifiable`` the masks, ``max_vif`` the largest
    variance inflation factor of the equilibrated ``J^T J`` (1 = orthogonal parameters).
    """

    params: dict
    stderr: dict
    objective: jax.Array
    dof: jax.Array
    converged: jax.Array
    identifiable: jax.Array
    max_vif: jax.Array


# ---------------------------------------------------------------------- small dense algebra
def cholesky(a):
    """Unrolled Cholesky factor of a small SPD matrix given as nested lists of lane scalars."""
    n = len(a)
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = a[i][j] - sum((low[i][k] * low[j][k] for k in range(j)), 0.0)
            if i == j:
                low[i][i] = jnp.sqrt(jnp.maximum(s, jnp.finfo(s.dtype).tiny))
            else:
                low[i][j] = s / low[j][j]
    return low


def cho_solve(low, b):
    """Solve ``L L^T x = b`` (unrolled forward and back substitution)."""
    n = len(b)
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((low[i][k] * y[k] for k in range(i)), 0.0)) / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0.0)) / low[i][i]
    return x


def inverse(a):
    """Inverse of a small SPD matrix (nested lists) through its unrolled Cholesky factor."""
    n = len(a)
    low = cholesky(a)
    one, zero = jnp.ones_like(a[0][0]), jnp.zeros_like(a[0][0])
    cols = [cho_solve(low, [one if i == j else zero for i in range(n)]) for j in range(n)]
    return [[cols[j][i] for j in range(n)] for i in range(n)]


class Normal(NamedTuple):
    """Arrow-structured normal equations of one lane: ``[[A, B], [B^T, D]]``, gradient ``g``.

    ``A`` (s x s) couples the shared variables; ``B[c]`` (s x k) and ``D[c]`` (k x k) are the
    blocks of channel ``c``; ``gs`` (s) and ``gc[c]`` (k) the halves of ``J^T r``.
    """

    A: list
    B: list
    D: list
    gs: list
    gc: list


def solve_arrow(nrm, lam):
    """Damped step ``-(N + lam diag N)^{-1} g`` by the Schur complement of the colour blocks."""
    s = len(nrm.A)
    damp = 1.0 + lam

    def damped(m):
        return [[m[i][j] * (damp if i == j else 1.0) for j in range(len(m))]
                for i in range(len(m))]

    a = damped(nrm.A)
    schur = [row[:] for row in a]
    rhs = list(nrm.gs)
    d_inv, dg = [], []
    for b, d, gc in zip(nrm.B, nrm.D, nrm.gc):
        di = inverse(damped(d))
        k = len(d)
        dib = [[sum(di[i][m] * b[j][m] for m in range(k)) for j in range(s)] for i in range(k)]
        dig = [sum(di[i][m] * gc[m] for m in range(k)) for i in range(k)]
        for i in range(s):
            rhs[i] = rhs[i] - sum(b[i][m] * dig[m] for m in range(k))
            for j in range(s):
                schur[i][j] = schur[i][j] - sum(b[i][m] * dib[m][j] for m in range(k))
        d_inv.append(di)
        dg.append((dib, dig))
    step_s = cho_solve(cholesky(schur), rhs)
    step_c = [[dig[i] - sum(dib[i][j] * step_s[j] for j in range(s)) for i in range(len(dig))]
              for dib, dig in dg]
    neg = lambda v: [-x for x in v]  # noqa: E731
    return neg(step_s), [neg(v) for v in step_c]


def inverse_diag(nrm):
    """Diagonal of ``N^{-1}`` (shared part, per-channel colour parts) via the Schur complement."""
    s = len(nrm.A)
    schur = [row[:] for row in nrm.A]
    parts = []
    for b, d in zip(nrm.B, nrm.D):
        di = inverse(d)
        k = len(d)
        dib = [[sum(di[i][m] * b[j][m] for m in range(k)) for j in range(s)] for i in range(k)]
        for i in range(s):
            for j in range(s):
                schur[i][j] = schur[i][j] - sum(b[i][m] * dib[m][j] for m in range(k))
        parts.append((di, dib))
    s_inv = inverse(schur)
    diag_s = [s_inv[i][i] for i in range(s)]
    diag_c = []
    for di, dib in parts:
        k = len(di)
        # (D^-1 + D^-1 B^T S^-1 B D^-1)_ii
        diag_c.append([di[i][i] + sum(dib[i][p] * s_inv[p][q] * dib[i][q]
                                      for p in range(s) for q in range(s)) for i in range(k)])
    return diag_s, diag_c


def equilibrated(nrm):
    """The normal matrix scaled to unit diagonal (its ``D`` blocks and ``A`` likewise)."""
    tiny = jnp.finfo(nrm.A[0][0].dtype).tiny
    inv_s = [1.0 / jnp.sqrt(jnp.maximum(nrm.A[i][i], tiny)) for i in range(len(nrm.A))]
    out_a = [[nrm.A[i][j] * inv_s[i] * inv_s[j] for j in range(len(inv_s))]
             for i in range(len(inv_s))]
    out_b, out_d = [], []
    for b, d in zip(nrm.B, nrm.D):
        inv_c = [1.0 / jnp.sqrt(jnp.maximum(d[i][i], tiny)) for i in range(len(d))]
        out_b.append([[b[i][m] * inv_s[i] * inv_c[m] for m in range(len(d))]
                      for i in range(len(inv_s))])
        out_d.append([[d[i][j] * inv_c[i] * inv_c[j] for j in range(len(d))]
                      for i in range(len(d))])
    return Normal(out_a, out_b, out_d, nrm.gs, nrm.gc), inv_s


# ---------------------------------------------------------------------- the model per lane
def to_params(model, shared, colour):
    """Model parameters from the solver variables of one lane."""
    if model.anisotropic:
        out = {"alpha_x": jnp.exp(shared[0]), "alpha_y": jnp.exp(shared[1]),
               "rotation": shared[2]}
    else:
        out = {"alpha": jnp.exp(shared[0])}
    out.update(colour)
    return out


def linearise(model, shared, colour, geo):
    """BRDF values ``(M, C)`` and directional derivatives of one lane.

    Returns ``f`` and ``jac`` of shape ``(s + k, M, C)``: one derivative per shared
    variable, then one per colour parameter with the tangent 1 in every channel. Channel
    ``c`` depends only on its own colour value, so that column holds ``df_c / dcolour_c`` of
    every channel at once.
    """
    wi, wo = geo
    s = shared.shape[0]
    names = free_names(model)[1]  # never dict order: pytree maps sort their keys

    def f(sh, col):
        return model.eval(to_params(model, sh, col), wi, wo)

    zero_s = jnp.zeros_like(shared)
    zero_c = {n: jnp.zeros_like(v) for n, v in colour.items()}
    tan_sh = jnp.stack([zero_s.at[i].set(1.0) for i in range(s)] + [zero_s] * len(names))
    tan_col = {n: jnp.stack([zero_c[n]] * s + [jnp.ones_like(colour[n]) if m == n else zero_c[n]
                                                 for m in names]) for n in names}
    primal = f(shared, colour)
    jac = jax.vmap(lambda ts, tc: jax.jvp(f, (shared, colour), (ts, tc))[1])(tan_sh, tan_col)
    return primal, jac


def _normal_terms(model, shared, colour, lane):
    """Residuals and arrow-structured normal equations of the log loss for one lane."""
    f, jac = linearise(model, shared, colour, lane.geo)
    s = shared.shape[0]
    n_col = len(colour)
    rss = 0.0
    a = [[0.0] * s for _ in range(s)]
    bs, ds, gs, gcs = [], [], [0.0] * s, []
    for c in range(lane.term.shape[0]):
        fc = f[:, c]
        inv = lane.weight[c] / (fc + lane.eps[c])  # d log(f + eps) / df, times the weight
        r = residual_from_term("log", fc, lane.term[c], lane.eps[c], None, lane.weight[c])
        cols = [jac[i, :, c] * inv for i in range(s + n_col)]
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
    """Apply a step: at most ``MAX_STEP`` per variable (log alpha, rotation; a zero rotation
    derivative at an isotropic start must not throw the angle away), projected onto the
    bounds, the rotation wrapped into [-pi/2, pi/2)."""
    lo, hi = LOG_ALPHA_BOUNDS
    shared = shared + jnp.clip(jnp.nan_to_num(d_sh), -MAX_STEP, MAX_STEP)
    if model.anisotropic:
        shared = jnp.concatenate([jnp.clip(shared[:2], lo, hi), _wrap_rotation(shared[2:])])
    else:
        shared = jnp.clip(shared, lo, hi)
    return shared, {n: jnp.clip(colour[n] + jnp.nan_to_num(d_col[n]), 0.0, 1.0)
                    for n in colour}


def _grid_candidates(model, dtype):
    rows = []
    for a in GRID_ALPHAS:
        if model.anisotropic:
            for ratio, rot in GRID_SHAPES:
                r = math.sqrt(ratio)
                rows.append([math.log(min(a * r, 1.0)), math.log(a / r), rot])
        else:
            rows.append([math.log(a)])
    return jnp.asarray(rows, dtype)


def _colour_start(model, shared, lane, y, n_ch):
    """Closed-form colours for one roughness candidate, and the log-loss objective there.

    The BRDF is affine in the colours: ``f_c = b0_c + sum_k colour_k,c b_k,c``, with ``b0``
    the model at zero colour and ``b_k`` its change when colour ``k`` is 1 (exact for an
    affine map; both from :meth:`microfit.Model.eval`). The colours minimise the
    relative squared error ``sum w (y - f)^2 / y^2`` per channel (close to the log loss),
    clipped to [0, 1].
    """
    names = free_names(model)[1]
    dtype = shared.dtype
    # f at zero colour, then at each colour parameter 1 (the others 0): one vmapped eval.
    settings = [{n: jnp.full(n_ch, 1.0 if n == m else 0.0, dtype) for n in names}
                for m in (None,) + names]
    stacked = {n: jnp.stack([st[n] for st in settings]) for n in names}
    evals = jax.vmap(lambda col: model.eval(to_params(model, shared, col), *lane.geo))(stacked)
    f = evals[0]
    jac = evals[1:] - evals[0]
    s = 0
    colours = {n: [] for n in names}
    obj = 0.0
    for c in range(n_ch):
        yc = y[c]
        w = lane.weight[c] / jnp.maximum(yc, lane.eps[c]) ** 2
        basis = [jac[s + m, :, c] for m in range(len(names))]
        t = yc - f[:, c]
        if len(names) == 1:
            sol = [jnp.sum(w * basis[0] * t) / jnp.maximum(jnp.sum(w * basis[0] ** 2),
                                                            jnp.finfo(dtype).tiny)]
        else:
            m11 = jnp.sum(w * basis[0] ** 2)
            m12 = jnp.sum(w * basis[0] * basis[1])
            m22 = jnp.sum(w * basis[1] ** 2)
            r1, r2 = jnp.sum(w * basis[0] * t), jnp.sum(w * basis[1] * t)
            det = jnp.maximum(m11 * m22 - m12 * m12, jnp.finfo(dtype).tiny)
            sol = [(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det]
        sol = [jnp.clip(jnp.nan_to_num(v, nan=0.5), 0.0, 1.0) for v in sol]
        fc = f[:, c] + sum(v * b for v, b in zip(sol, basis))
        r = residual_from_term("log", fc, lane.term[c], lane.eps[c], None, lane.weight[c])
        obj = obj + jnp.sum(r * r)
        for n, v in zip(names, sol):
            colours[n].append(v)
    return {n: jnp.stack(v) for n, v in colours.items()}, obj


def _gn_small(nrm, s2, tol):
    """Whether the undamped Gauss-Newton step is below ``tol`` standard errors everywhere."""
    st_s, st_c = solve_arrow(nrm, jnp.zeros_like(s2))
    var_s, var_c = inverse_diag(nrm)
    ok = jnp.asarray(True)
    for d, v in zip(st_s, var_s):
        ok &= d * d <= tol**2 * s2 * v
    for dc, vc in zip(st_c, var_c):
        for d, v in zip(dc, vc):
            ok &= d * d <= tol**2 * s2 * v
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


def _fit_lane(y, weight, geo, cands, *, config, n_ch):
    """Fit one texel (vmapped over lanes by :func:`_fit_batch`)."""
    model = config.model
    dtype = y.dtype
    names = free_names(model)[1]
    peak = jnp.max(jnp.where(weight > 0, y, 0.0), axis=1)
    eps = LOG_FLOOR * jnp.where(peak > 0, peak, 1.0)
    ypos = jnp.where(weight > 0, jnp.maximum(y, 0.0), 1.0)
    term = jnp.log(ypos + eps[:, None])
    lane = _Lane(geo, term, weight, eps)

    # 1. The shared grid: closed-form colours per candidate, the best candidate per lane.
    cols, objs = jax.vmap(lambda sh: _colour_start(model, sh, lane, ypos, n_ch))(cands)
    objs = jnp.nan_to_num(objs, nan=jnp.inf)
    best = jnp.argmin(objs)
    shared0 = cands[best]
    colour0 = {n: v[best] for n, v in cols.items()}

    # 2. Levenberg-Marquardt, a fixed number of steps, one linearisation each: a step
    #    evaluates the pending candidate, keeps it if the objective did not rise (else takes
    #    it back and raises the damping), and proposes the next one. Converged lanes freeze.
    n_free = shared0.shape[0] + len(names) * n_ch
    n_res = jnp.sum(weight > 0)
    dof = jnp.maximum(n_res - n_free, 1)

    def step(state, _):
        shared, colour, rss, nrm, cand_sh, cand_col, st, lam, done = state
        rss_new, nrm_new = _normal_terms(model, cand_sh, cand_col, lane)
        better = (rss_new <= rss) & jnp.isfinite(rss_new) & ~done
        pick = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(better, a, b), new, old)
        shared, colour, nrm = pick((cand_sh, cand_col, nrm_new), (shared, colour, nrm))
        rss = jnp.where(better, rss_new, rss)
        first = ~jnp.isfinite(state[2])
        # Converged: an accepted, nearly undamped step below step_tol standard errors (a
        # heavily damped step is short without the lane being at the optimum).
        small = _step_small(*st, nrm, rss / dof, config.step_tol) & (lam <= NEAR_GN_DAMPING)
        done = done | (better & ~first & small)
        lam = jnp.where(done | first, lam, jnp.where(better, lam * 0.3, lam * 8.0))
        done = done | (lam > 1e8)
        st_s, st_c = solve_arrow(nrm, lam)
        d_sh, d_col = _flat(jnp.stack(st_s), st_c, names)
        cand_sh, cand_col = _take_step(model, shared, colour, d_sh, d_col)
        return (shared, colour, rss, nrm, cand_sh, cand_col, (st_s, st_c), lam, done), None

    zeros = jax.tree_util.tree_map(jnp.zeros_like,
                                   _normal_terms_shape(shared0, n_ch, len(names), dtype))
    st0 = ([jnp.zeros((), dtype)] * shared0.shape[0],
           [[jnp.zeros((), dtype)] * len(names) for _ in range(n_ch)])
    state = (shared0, colour0, jnp.asarray(jnp.inf, dtype), zeros, shared0, colour0, st0,
             jnp.asarray(1e-3, dtype), jnp.asarray(False))
    state, _ = jax.lax.scan(step, state, None, length=config.steps + 1)
    shared, colour, rss, nrm = state[:4]

    # 3. Uncertainty, masks.
    converged = _gn_small(nrm, rss / dof, config.step_tol) & jnp.isfinite(rss)
    s2 = rss / dof
    var_s, var_c = inverse_diag(nrm)
    eq, _ = equilibrated(nrm)
    vif_s, vif_c = inverse_diag(eq)
    vifs = jnp.stack(vif_s + [v for vc in vif_c for v in vc])
    max_vif = jnp.max(jnp.where(jnp.isfinite(vifs) & (vifs > 0), vifs, jnp.inf))
    se_s = jnp.sqrt(s2 * jnp.stack(var_s))
    se_c = {n: jnp.sqrt(s2 * jnp.stack([var_c[c][m] for c in range(n_ch)]))
            for m, n in enumerate(names)}
    n_log = 2 if model.anisotropic else 1
    identifiable = (max_vif < MAX_VIF) & jnp.all(se_s[:n_log] < MAX_LOG_ALPHA_SE)
    identifiable &= jnp.all(jnp.isfinite(se_s))
    for v in se_c.values():
        identifiable &= jnp.all(v < MAX_COLOUR_SE)
    if model.anisotropic:  # a near-isotropic texel leaves the rotation undetermined
        identifiable &= se_s[2] < MAX_ROTATION_SE

    params = to_params(model, shared, colour)
    stderr = dict(se_c)
    if model.anisotropic:
        # One of the two equivalent solutions: (ax, ay, rot) = (ay, ax, rot + pi/2).
        swap = params["alpha_x"] < params["alpha_y"]
        ax, ay = params["alpha_x"], params["alpha_y"]
        se_x, se_y = ax * se_s[0], ay * se_s[1]
        params["alpha_x"], params["alpha_y"] = jnp.where(swap, ay, ax), jnp.where(swap, ax, ay)
        params["rotation"] = _wrap_rotation(params["rotation"] + jnp.where(swap, 0.5 * math.pi,
                                                                             0.0))
        stderr.update(alpha_x=jnp.where(swap, se_y, se_x), alpha_y=jnp.where(swap, se_x, se_y),
                      rotation=se_s[2])
    else:
        stderr["alpha"] = params["alpha"] * se_s[0]
    return TexelFit(params, stderr, rss, dof, converged, identifiable, max_vif)


def _wrap_rotation(rot):
    """Rotation modulo pi into [-pi/2, pi/2) (the anisotropic NDF is symmetric under pi)."""
    return jnp.mod(rot + 0.5 * math.pi, math.pi) - 0.5 * math.pi


def _fit_batch_impl(y, weight, wi, wo, *, config, shared_geometry):
    """``y``, ``weight``: (T, C, M); ``wi``, ``wo``: (M, 3) shared or (T, M, 3) per texel."""
    dtype = y.dtype
    cands = _grid_candidates(config.model, dtype)
    geo_axis = None if shared_geometry else 0
    fn = partial(_fit_lane, config=config, n_ch=y.shape[1])
    return jax.vmap(fn, in_axes=(0, 0, (geo_axis, geo_axis), None))(y, weight, (wi, wo), cands)


_fit_batch = jax.jit(_fit_batch_impl, static_argnames=("config", "shared_geometry"))


@lru_cache(maxsize=None)
def _fit_sharded(config, shared_geometry, sharding):
    """The solver under ``shard_map``: each device runs the program of its own lanes."""
    from jax.sharding import PartitionSpec as P

    geo = P() if shared_geometry else P("texels")
    fn = partial(_fit_batch_impl, config=config, shared_geometry=shared_geometry)
    return jax.jit(jax.shard_map(fn, mesh=sharding.lanes.mesh,
                                 in_specs=(P("texels"), P("texels"), geo, geo),
                                 out_specs=P("texels"), check_vma=False))


def fit_texels(y, wi, wo, weight=None, *, config=SolverConfig(), sharding=None):
    """Fit ``config.model`` to every texel's samples at once.

    Parameters
    ----------
    y : array_like, shape (T, M, C)
        BRDF samples (1/sr) of ``T`` texels, ``M`` light/view pairs, ``C`` channels.
    wi, wo : array_like, shape (M, 3) or (T, M, 3)
        Unit directions in the local frame, shared by all texels or one set per texel.
    weight : array_like, shape (T, M) or (T, M, C), optional
        Per-sample weight; 0 drops a sample (a non-finite or missing pixel).
    config : SolverConfig
    sharding : microfit.maps.sharding.TexelSharding, optional
        Split the texels over devices (``T`` must be a multiple of the device count).

    Returns
    -------
    TexelFit
        Arrays on the device (``jax.device_get`` them).
    """
    dtype = jnp.dtype(config.dtype)
    with jax.enable_x64(config.dtype == "float64"):
        y = jnp.asarray(y, dtype)
        if y.ndim != 3:
            raise ValueError(f"y must have shape (texels, samples, channels), got {y.shape}")
        t, m, c = y.shape
        if weight is None:
            weight = jnp.ones((t, m, c), dtype)
        weight = jnp.asarray(weight, dtype)
        if weight.ndim == 2:
            weight = jnp.broadcast_to(weight[:, :, None], (t, m, c))
        finite = jnp.isfinite(y)
        weight = jnp.where(finite, weight, 0.0)
        y = jnp.where(finite, y, 0.0)
        wi, wo = jnp.asarray(wi, dtype), jnp.asarray(wo, dtype)
        shared = wi.ndim == 2
        y, weight = jnp.swapaxes(y, 1, 2), jnp.swapaxes(weight, 1, 2)
        if sharding is not None:
            if t % sharding.n_devices:
                raise ValueError(f"{t} texels do not split over {sharding.n_devices} devices")
            y, weight = (jax.device_put(a, sharding.lanes) for a in (y, weight))
            geo = sharding.replicated if shared else sharding.lanes
            wi, wo = (jax.device_put(a, geo) for a in (wi, wo))
            return _fit_sharded(config, shared, sharding)(y, weight, wi, wo)
        return _fit_batch(y, weight, wi, wo, config=config, shared_geometry=shared)
