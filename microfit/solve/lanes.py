"""Many small least-squares problems at once: one texel per vmapped lane.

A spatially varying capture is a map of small tables (one per texel, a few dozen light/view
pairs each). A general solver in a while loop makes every lane wait for the slowest; a batched
LAPACK call per step is slow on small matrices (jax#1139). Here, for each lane:

1. **The affine colour basis.** With Schlick's Fresnel and a Lambertian lobe the BRDF is
   affine in F0 and the albedo, with the same basis in every channel (:func:`basis`: the
   model evaluated once per colour setting on one channel, from the directions'
   :func:`microfit.model.geometry`, computed once per call). Colour derivatives are the
   basis itself; only the roughness variables need a ``jvp``. (Multiple scattering is not
   affine in F0: those models use the general :func:`linearise`.) In :mod:`.lane_model`.
2. **Grid start shared across texels.** A few roughness candidates (the same for every
   lane); for each, the colours in closed form and a logarithm-free proxy of the log loss;
   the best candidate per lane, refined by a parabola along log alpha, starts the solve
   (:mod:`.lane_start`).
3. **Levenberg-Marquardt steps in a** ``lax.while_loop`` **with a per-lane** ``done``
   **mask**, one linearisation each, until the lane converges or reaches its step cap, by
   the one Levenberg-Marquardt rule of every entry point (:mod:`microfit.solve.lm`: the
   floored Marquardt damping, the gain ratio, the stopping tests, with Marquardt's fixed
   damping factors, :data:`~microfit.solve.lm.FIXED_FACTORS`; the dense normal equations of
   :func:`microfit.fit` use the same functions with Nielsen's update). A lane stops
   once its Gauss-Newton step is below ``step_tol`` standard errors (the verdict's test:
   a lane stopped by it is a converged one) or by the rule's other stopping tests. A colour
   on its bound (0 or 1, the gradient pointing out) is held there, as the general engine
   holds an entry on its bound: the step and covariance are conditional on it
   (:func:`~.lane_verdict.held_on_bound`). This module: the step loop and its two passes.
   Anisotropic roughness is solved for in ``(ln alpha, d cos 2 phi, d sin 2 phi)``
   (:func:`~.lane_records.free_names`), which has no singularity at isotropy, from a
   near-isotropic start: 8 steps converge 99.6 % of bench_maps' anisotropic texels, where 20
   steps in ``(ln alpha_x, ln alpha_y, phi)`` from a grid of shapes converged 91 %.
4. **The normal equations solved through their structure.** The roughness variables couple
   to every channel, each colour parameter (``f0_c``, ``diffuse_c``) only to its own
   channel: ``J^T J`` is an arrow matrix whose colour part is block diagonal. The colour
   blocks (1 x 1 or 2 x 2) are eliminated per channel and the Schur complement (1 x 1 or
   3 x 3) is solved by an unrolled Cholesky on lane arrays: elementwise arithmetic, no LAPACK
   (the sums: :func:`~.lane_model.normal_terms`; the algebra: :mod:`.arrow`).
5. **Uncertainty and masks per lane:** Laplace covariance ``s^2 (J^T J)^{-1}`` with
   ``s^2 = rss / dof`` (:mod:`.lane_start`: samples under the log floor count by
   ``y/(y+eps)``), the delta method to ``(alpha_x, alpha_y, rotation)``, the variance
   inflation factors (identifiability), the convergence mask and the objective
   (:mod:`.lane_verdict`).

On the machine side: on the CPU lanes run :data:`LANE_CHUNK` at a time (``lax.map`` over
chunks of vmapped lanes), so a step's per-sample intermediates stay in cache (the unchunked
program streamed ~300 KB per texel through memory); :func:`~microfit.solve.texels.run_lanes`
(:mod:`microfit.solve.texels`) splits a batch over the cores. The small dense algebra is
:mod:`microfit.solve.arrow`; the settings and records are :mod:`.lane_records`. Every public
name of the lane engine stays importable from this module.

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
from functools import partial

import jax
import jax.numpy as jnp

from ..model import geometry
from .arrow import diagonal, newton, quadratic, solve_damped
from .constants import LANE_ALPHA_MIN
from .constants import LOG_FLOOR as LOG_FLOOR
from .lane_model import basis as basis
from .lane_model import linearise as linearise
from .lane_model import normal_terms, polar
from .lane_model import to_params as to_params
from .lane_records import DEFAULT_STEPS as DEFAULT_STEPS
from .lane_records import SolverConfig as SolverConfig
from .lane_records import TexelFit as TexelFit
from .lane_records import LaneData, LaneState
from .lane_records import free_names as free_names
from .lane_start import ISOTROPIC_START as ISOTROPIC_START
from .lane_start import grid_candidates, start_lane
from .lane_verdict import MAX_COLOUR_SE as MAX_COLOUR_SE
from .lane_verdict import MAX_LOG_ALPHA_SE as MAX_LOG_ALPHA_SE
from .lane_verdict import MAX_ROTATION_SE as MAX_ROTATION_SE
from .lane_verdict import MAX_VIF as MAX_VIF
from .lane_verdict import gn_small, held_on_bound, hold, lane_result
from .lm import ATOL, FIXED_FACTORS, RTOL, damping_scale, gain_update, stopped

__all__ = ["SolverConfig", "TexelFit", "free_names", "to_params", "basis", "linearise",
           "fit_lanes", "fit_lanes_impl", "LOG_FLOOR", "LANE_CHUNK"]

#: Lanes vmapped together inside the solver program (a chunk's intermediates stay in cache).
LANE_CHUNK = 128

#: Steps of the first pass, in which every lane takes part (:func:`fit_lanes_impl`). On
#: bench_maps' 4,096 GGX texels (float64) the one rule stops 85.6 % of the isotropic lanes
#: within 6 steps (96.3 % within 7) and 99.8 % of the anisotropic within 8; a chunk runs as
#: long as its slowest lane, so a shorter first pass and a larger second one (6 and 1/6
#: against 7 and 1/8) took 0.212 against 0.245 s for the isotropic float32 texels (one
#: run each, quiet machine; 2026-12-24).
FIRST_PASS_STEPS = {("ggx", False): 6, ("ggx", True): 8, ("beckmann", False): 14,
                    ("beckmann", True): 20}

#: Share of the lanes the second pass takes (the lanes not done after the first).
STRAGGLER_SHARE = 1.0 / 6.0

#: Largest change of a shared variable in one step (log alpha: a factor e; rotation: rad).
MAX_STEP = 0.5

#: Bounds of the solver variables (log alpha; colours in [0, 1]).
LOG_ALPHA_BOUNDS = (math.log(LANE_ALPHA_MIN), 0.0)


def _take_step(model, shared, colour, d_sh, d_col):
    """Apply a step: at most ``MAX_STEP`` per shared variable, projected onto the bounds
    (anisotropic: both ``ln alpha_x`` and ``ln alpha_y`` within them, by shortening the
    anisotropy vector)."""
    lo, hi = LOG_ALPHA_BOUNDS
    shared = shared + jnp.clip(jnp.nan_to_num(d_sh), -MAX_STEP, MAX_STEP)
    m = jnp.clip(shared[0], lo, hi)
    if model.anisotropic:
        d, _ = polar(shared[1], shared[2])
        room = jnp.minimum(m - lo, hi - m)
        scale = jnp.where(d > room, room / jnp.where(d > 0, d, 1.0), 1.0)
        shared = jnp.stack([m, shared[1] * scale, shared[2] * scale])
    else:
        shared = m[None]
    return shared, {n: jnp.clip(colour[n] + jnp.nan_to_num(d_col[n]), 0.0, 1.0)
                    for n in colour}


def _held(state, names):
    """The normal equations of the lane's accepted point with its colours on their bounds
    held (:func:`~.lane_verdict.held_on_bound`)."""
    return hold(state.nrm, held_on_bound(state.colour, state.nrm, names))


def _trial(model, state, names):
    """The trial point of the next pass: the damped step of the one rule
    (:func:`~microfit.solve.lm.damping_scale`) through the arrow structure, projected onto
    the bounds (:func:`_take_step`), and the step taken ``(shared (s,), colour {name: (C,)})``;
    the start itself on the first pass."""
    held = _held(state, names)
    ds, dc = diagonal(held)
    n_s = len(ds)
    scale = damping_scale(jnp.stack(ds + [v for vc in dc for v in vc]), jnp) * state.mu
    k = len(names)
    add = ([scale[i] for i in range(n_s)],
           [[scale[n_s + c * k + m] for m in range(k)] for c in range(len(dc))])
    st_s, st_c = solve_damped(held, add)
    first = state.steps == 0
    d_sh = jnp.where(first, 0.0, jnp.stack(st_s))
    d_col = {n: jnp.where(first, 0.0, jnp.stack([st_c[c][m] for c in range(len(st_c))]))
             for m, n in enumerate(names)}
    shared, colour = _take_step(model, state.shared, state.colour, d_sh, d_col)
    return shared, colour, (shared - state.shared,
                            {n: colour[n] - state.colour[n] for n in names})


def _iterate(state, data, geo, dof_raw, cap, *, config):
    """Levenberg-Marquardt from ``state`` by the one rule (:mod:`microfit.solve.lm`) until
    the lane stops or has taken ``cap`` steps, one linearisation each: a pass evaluates the
    trial point (:func:`_trial`), accepts it by its gain ratio, updates the damping, and
    stops when the remaining Gauss-Newton step is below ``step_tol`` standard errors (the
    verdict's test, :func:`~.lane_verdict.gn_small`) or the rule's other stopping tests hold.
    Vmapped, a stopped lane is frozen while the others go on."""
    model = config.model
    names = free_names(model).colour
    lane = LaneData(geo, *data)
    dof = jnp.maximum(dof_raw, 1.0)

    def step(st):
        shared_t, colour_t, (h_sh, h_col) = _trial(model, st, names)
        rss_new, nrm_new = normal_terms(model, shared_t, colour_t, lane)
        first = st.steps == 0
        h_c = [[h_col[n][c] for n in names] for c in range(len(st.nrm.D))]
        predicted = -quadratic(st.nrm, list(h_sh), h_c)
        gain = gain_update(first, st.rss, rss_new, predicted, st.mu, st.nu, jnp, FIXED_FACTORS)
        pick = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(gain.accept, a, b), new, old)
        shared, colour, nrm, rss = pick((shared_t, colour_t, nrm_new, rss_new),
                                        (st.shared, st.colour, st.nrm, st.rss))
        held = _held(st._replace(colour=colour, nrm=nrm), names)
        ok = gn_small(newton(held), rss / dof, config.step_tol) & jnp.isfinite(rss)
        z = jnp.concatenate([shared] + [colour[n] for n in names])
        h = jnp.concatenate([h_sh] + [h_col[n] for n in names])
        g = jnp.stack(list(nrm.gs) + [v for vc in nrm.gc for v in vc])
        done = stopped(first, gain, ok, predicted, rss, step=jnp.max(jnp.abs(h)),
                       size=1.0 + jnp.max(jnp.abs(z)), gradient=jnp.max(jnp.abs(g)),
                       rtol=RTOL, atol=ATOL, xp=jnp)
        return LaneState(shared, colour, rss, nrm, gain.mu, gain.nu, done, st.steps + 1)

    # (the first pass only evaluates the start: cap + 1 passes)
    return jax.lax.while_loop(lambda st: ~st.done & (st.steps <= cap), step, state)


def _chunk_ids(t, chunk):
    """Lanes ``0 .. t-1`` padded with ``t`` (no lane) to a whole number of chunks."""
    n = -(-t // chunk) * chunk
    return jnp.where(jnp.arange(n) < t, jnp.arange(n), t)


def _passes(state, data, geo, dof_raw, *, config, chunk, shared_geometry):
    """Both passes of :func:`fit_lanes_impl` through one step loop (traced and compiled once:
    the loop is most of the program's compile time).

    A pass runs chunks of ``chunk`` lanes, each chunk's lanes gathered by index, stepped by
    :func:`_iterate` to the pass's cap and scattered back: the first pass takes every lane
    to ``FIRST_PASS_STEPS``, the second the first ``ceil(T * STRAGGLER_SHARE)`` lanes not
    done to ``config.steps`` (only the chunks that hold one). A padding lane (index ``T``)
    starts done and is dropped.
    """
    t = state.done.shape[0]
    k = min(t, max(1, math.ceil(t * STRAGGLER_SHARE)))
    ids = _chunk_ids(t, chunk)
    n_first = ids.shape[0] // chunk
    first_cap = min(FIRST_PASS_STEPS[config.model.ndf, bool(config.model.anisotropic)],
                    int(config.steps))
    caps = jnp.asarray([first_cap, int(config.steps)], jnp.int32)
    geo_axis = None if shared_geometry else 0
    run = jax.vmap(partial(_iterate, config=config), in_axes=(0, 0, geo_axis, 0, None))

    def one_pass(p, state):
        late = jnp.nonzero(~state.done, size=ids.shape[0], fill_value=t)[0]
        late = jnp.where(jnp.arange(ids.shape[0]) < k, late, t)
        lanes = jnp.where(p == 0, ids, late)
        n = jnp.where(p == 0, n_first, -(-jnp.minimum(jnp.sum(~state.done), k) // chunk))

        def one_chunk(i, state):
            at = jax.lax.dynamic_slice_in_dim(lanes, i * chunk, chunk)
            safe = jnp.minimum(at, t - 1)
            take = lambda tree: jax.tree_util.tree_map(lambda x: x[safe], tree)  # noqa: E731
            start = take(state)
            start = start._replace(done=start.done | (at >= t))
            part = run(start, take(data), geo if shared_geometry else take(geo),
                       dof_raw[safe], caps[p])
            return jax.tree_util.tree_map(lambda full, x: full.at[at].set(x, mode="drop"),
                                          state, part)

        return jax.lax.fori_loop(0, n, one_chunk, state)

    return jax.lax.fori_loop(0, 2, one_pass, state)


def fit_lanes_impl(y, weight, wi, wo, *, config, shared_geometry):
    """``y``, ``weight``: (T, C, M); ``wi``, ``wo``: (M, 3) shared or (T, M, 3) per texel.

    Two passes. Every lane runs until it is done or has taken ``FIRST_PASS_STEPS`` (the
    step count that finishes ~99 % of lanes); then the lanes not done, up to
    ``ceil(T * STRAGGLER_SHARE)`` of them, gathered into chunks, go on to the cap
    ``config.steps``. The lanes of a chunk run as long as the slowest of them, so a few slow
    lanes spread over every chunk would hold all of them; gathered, they hold only each
    other (a lane beyond that share keeps its first-pass state and its verdict). On the CPU
    lanes run ``LANE_CHUNK`` at a time (chunks of vmapped lanes), so a step's per-sample
    intermediates stay in cache instead of streaming through memory. The two passes share
    one step loop (:func:`_passes`).

    Returns the :class:`TexelFit` of every lane (without its lack-of-fit test) and the
    lanes' weighted log residuals ``(T, C, M)`` at their solutions.
    """
    dtype = y.dtype
    t = y.shape[0]
    cands = grid_candidates(config.model, dtype)
    geo = geometry(wi, wo, dtype)  # once, not once per step
    # (an accelerator runs every lane at once: chunks would only serialise its work)
    cpu = jax.default_backend() == "cpu"
    chunk = min(LANE_CHUNK, t) if cpu else t
    start = partial(start_lane, cands=cands, config=config)
    if shared_geometry:
        state, data, dof_raw = jax.lax.map(lambda a: start(a[0], a[1], geo), (y, weight),
                                           batch_size=chunk)
    else:
        state, data, dof_raw = jax.lax.map(lambda a: start(a[0], a[1], a[2]),
                                           (y, weight, geo), batch_size=chunk)
    # The step loop's chunk: at most the second pass's lanes (whole chunks of them), so one
    # loop of one width serves both passes. Below 8 * LANE_CHUNK lanes the first pass runs
    # narrower chunks than the start (more steps of smaller arrays: at 256 lanes of 64
    # samples, iso float64, 41 against 45 ms CPU, 31 against 27 ms wall, as one program of
    # two separate loops); on an accelerator it runs in 1 / STRAGGLER_SHARE chunks (not
    # measured).
    width = min(chunk, math.ceil(t * STRAGGLER_SHARE))
    state = _passes(state, data, geo, dof_raw, config=config, chunk=width,
                    shared_geometry=shared_geometry)
    if shared_geometry:
        return jax.lax.map(lambda a: lane_result(a[0], a[1], a[2], geo, config=config),
                           (state, dof_raw, data), batch_size=chunk)
    return jax.lax.map(lambda a: lane_result(a[0], a[1], a[2], a[3], config=config),
                       (state, dof_raw, data, geo), batch_size=chunk)


fit_lanes = jax.jit(fit_lanes_impl, static_argnames=("config", "shared_geometry"))
