"""The ensemble run: walker start, emcee's sampler loop, convergence, burn-in and thinning.

Walkers start from the Laplace approximation of the least-squares fit (inside the prior's
support), so the chain starts near the posterior's bulk. The run stops when the chain is longer
than ``tau_factor`` (50) integrated autocorrelation times of every entry (Sokal's automatic
window, ``c = 5``, as emcee estimates it), or at the step cap; burn-in ``2 max(tau)``,
thinning ``min(tau) / 2`` (emcee's documentation). With a chain path, the chain is saved
periodically, at the end and on interruption, and a later call resumes it bit for bit.

Moves (:data:`MOVES`): ``"laplace-de"`` (default) mixes an independence proposal from the
Laplace approximation (a Student-t around the least-squares point, :func:`laplace_move`;
50 %) with differential evolution (ter Braak 2006; 50 %). On a near-Gaussian posterior most
independence proposals are accepted and successive states are nearly independent, so the
autocorrelation time is a few steps; where the Laplace approximation is poor, the
differential-evolution half still moves the walkers (and the convergence check sees the
longer autocorrelation time). ``"de"`` is differential evolution alone, ``"de-snooker"``
with snooker updates (ter Braak & Vrugt 2008; 20 %), ``"stretch"`` the affine-invariant move
of Goodman & Weare (2010). Measured autocorrelation times on a 6-parameter anisotropic fit
of 10^4 rows: about 5, 17, 20 and 60 steps (``benchmarks/bench_posterior.py moves``).

References
----------
C. J. F. ter Braak, "A Markov Chain Monte Carlo version of the genetic algorithm Differential
Evolution", Statistics and Computing 16, 239-249, 2006.
C. J. F. ter Braak, J. A. Vrugt, "Differential Evolution Markov Chain with snooker updater and
fewer chains", Statistics and Computing 18, 435-446, 2008.
J. Goodman, J. Weare, Comm. App. Math. Comp. Sci. 5(1), 65-80, 2010.
L. Tierney, "Markov chains for exploring posterior distributions", Annals of Statistics 22,
1701-1728, 1994 (independence samplers).
A. D. Sokal, *Monte Carlo Methods in Statistical Mechanics*, 1997.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._chain import CHAIN_FORMAT, load_chain, save_chain
from ._prior import NUISANCE_BOUNDS

__all__ = ["MOVES", "Laplace", "Run", "Reduced", "RunSettings", "emcee_moves",
           "initial_positions", "integrated_time", "laplace_approximation", "laplace_moments",
           "laplace_move", "run_ensemble", "reduce_run"]

#: Move mixtures of emcee (name -> ``[(move, weight), ...]`` built by :func:`emcee_moves`).
MOVES = ("laplace-de", "de", "de-snooker", "stretch")

#: Share of the Laplace independence move in ``"laplace-de"``.
LAPLACE_WEIGHT = 0.5


class RunSettings(NamedTuple):
    """How long to run, when to check and save, and which moves to use."""

    walkers: int
    steps: int
    """Step cap (total chain length, resumed steps included)."""
    seed: int
    progress: object
    chain_path: object
    tau_factor: float
    check_every: int
    save_every: float
    moves: str = "laplace-de"


class Run(NamedTuple):
    """The outcome of :func:`run_ensemble`."""

    chain: np.ndarray
    """``(n, walkers, P)`` every step of every walker."""
    log_prob: np.ndarray
    """``(n, walkers)``."""
    n: int
    resumed: int
    """Steps read back from the chain file."""
    acceptance: np.ndarray
    """Acceptance fraction per walker."""
    tau: np.ndarray
    converged: bool
    walkers: int


class Reduced(NamedTuple):
    """The flat chain after burn-in and thinning, and the run's warnings."""

    flat: np.ndarray
    burn_in: int
    thin: int
    warnings: list


def emcee_moves(name, approx=None):
    """emcee's move list for ``name`` (one of :data:`MOVES`); ``"laplace-de"`` needs the
    :class:`Laplace` approximation ``approx``."""
    import emcee

    if name == "laplace-de":
        if approx is None:
            raise ValueError("moves='laplace-de' needs the Laplace approximation")
        return [(laplace_move(approx), LAPLACE_WEIGHT), (emcee.moves.DEMove(), 1 - LAPLACE_WEIGHT)]
    if name == "de-snooker":
        return [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]
    if name == "de":
        return [(emcee.moves.DEMove(), 1.0)]
    if name == "stretch":
        return [(emcee.moves.StretchMove(), 1.0)]
    raise ValueError(f"unknown moves {name!r}; valid: " + ", ".join(map(repr, MOVES)))


# ---------------------------------------------------------------------- the start
def laplace_moments(target, fit_result):
    """The least-squares point and covariance of the sampled entries (nuisance included)."""
    k = target.layout.size
    centre = np.empty(target.ndim)
    start = 0
    for name, size in zip(target.layout.names, target.layout.sizes):
        centre[start : start + size] = np.atleast_1d(np.asarray(fit_result.params[name], float))
        start += size
    cov = np.full((target.ndim, target.ndim), np.nan)
    names = list(fit_result.covariance_names)
    src = np.asarray(fit_result.covariance, dtype=float)
    for i, li in enumerate(target.labels[:k]):
        for j, lj in enumerate(target.labels[:k]):
            if li in names and lj in names and src.shape == (len(names), len(names)):
                cov[i, j] = src[names.index(li), names.index(lj)]
    if target.nuisance:
        # Residual scale of the fit: its objective is the mean square of the same residual.
        rss = fit_result.diagnostics.objective
        n = target.n_res
        s_hat = math.sqrt(rss * n / max(n - k, 1)) if rss and math.isfinite(rss) else 1.0
        centre[k] = min(max(s_hat, 2 * NUISANCE_BOUNDS[0]), 0.5 * NUISANCE_BOUNDS[1])
        cov[k, :] = cov[:, k] = 0.0
        cov[k, k] = (centre[k] / math.sqrt(2.0 * n)) ** 2
    return centre, cov


class Laplace(NamedTuple):
    """The Laplace approximation of the posterior, ready to draw from."""

    centre: np.ndarray
    """The least-squares point, nudged inside the support."""
    chol: np.ndarray
    """Lower Cholesky factor of the covariance (entries without a Laplace variance get a
    small one of their own, uncorrelated)."""


def laplace_approximation(target, fit_result):
    """The :class:`Laplace` approximation of ``target``'s posterior from ``fit_result``."""
    centre, cov = laplace_moments(target, fit_result)
    width = target.hi - target.lo
    diag = np.diag(cov).copy()
    fallback = 1e-3 * np.minimum(width, np.maximum(np.abs(centre), 1e-3))
    bad = ~np.isfinite(diag) | (diag <= 0)
    cov_use = np.where(np.isfinite(cov), cov, 0.0)
    cov_use[bad, :] = cov_use[:, bad] = 0.0
    cov_use[bad, bad] = fallback[bad] ** 2
    try:
        chol = np.linalg.cholesky(cov_use + 1e-12 * np.diag(np.diag(cov_use)))
    except np.linalg.LinAlgError:
        chol = np.diag(np.sqrt(np.diag(cov_use)))
    # Centres on a bound (or a rotation/axis constraint) are nudged inside first.
    centre = np.clip(centre, target.lo + 1e-9 * width, target.hi - 1e-9 * width)
    if target.ordered is not None and centre[target.ordered[0]] < centre[target.ordered[1]]:
        centre[target.ordered[0]] = centre[target.ordered[1]]
    return Laplace(centre, chol)


def initial_positions(target, fit_result, walkers, rng, log_prob, init_scale):
    """Walkers drawn from the Laplace approximation, inside the prior's support, and their
    log-probabilities (``(walkers, P)``, ``(walkers,)``)."""
    centre, chol = laplace_approximation(target, fit_result)
    out, out_lp = np.empty((0, target.ndim)), np.empty(0)
    scale = float(init_scale)
    for attempt in range(200):
        draw = centre + scale * rng.standard_normal((4 * walkers, target.ndim)) @ chol.T
        draw = draw[target.inside(draw)][: walkers - len(out)]
        if draw.size:
            lp = log_prob(draw)
            out = np.concatenate([out, draw[np.isfinite(lp)]])
            out_lp = np.concatenate([out_lp, lp[np.isfinite(lp)]])
        if len(out) == walkers:
            return out, out_lp
        if attempt % 20 == 19:
            scale *= 0.5
    raise RuntimeError(
        f"could not place {walkers} walkers with a finite posterior around the least-squares "
        f"solution (got {len(out)}); check the fit and the priors"
    )


#: Independence proposal from the Laplace approximation: a multivariate Student-t with these
#: degrees of freedom, its scale matrix the Laplace covariance times ``LAPLACE_SCALE**2``
#: (heavier tails and a wider core than a near-Gaussian posterior's, so the ratio
#: posterior/proposal stays bounded: the condition for a uniformly ergodic independence
#: sampler, Tierney 1994).
LAPLACE_DF = 5.0
LAPLACE_SCALE = 1.25


def laplace_move(approx, df=LAPLACE_DF, scale=LAPLACE_SCALE):
    """emcee's Metropolis-Hastings move with the independence proposal of ``approx``.

    Every walker proposes a fresh draw ``x'`` from the Student-t around the least-squares
    point, accepted with probability ``min(1, p(x') q(x) / (p(x) q(x')))``. On a posterior
    close to its Laplace approximation most proposals are accepted and successive states are
    nearly independent (autocorrelation time of a few steps); where it is not, the
    differential-evolution share of the mixture still moves the walkers.
    """
    import emcee

    centre = approx.centre
    factor = scale * approx.chol
    d = len(centre)

    def log_q(x):
        y = np.linalg.solve(factor, (x - centre).T)
        return -0.5 * (df + d) * np.log1p(np.sum(y * y, axis=0) / df)

    def proposal(coords, random):
        n = len(coords)
        z = random.standard_normal((n, d)) @ factor.T
        new = centre + z / np.sqrt(random.chisquare(df, size=n) / df)[:, None]
        return new, log_q(coords) - log_q(new)

    return emcee.moves.MHMove(proposal)


# ---------------------------------------------------------------------- the run
def integrated_time(chain):
    """emcee's integrated autocorrelation time (Sokal's window, ``c = 5``) of every column."""
    import emcee

    if len(chain) < 2:
        return np.full(chain.shape[-1], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):  # a walker that never moved: NaN
        return emcee.autocorr.integrated_time(chain, c=5, tol=0, quiet=True)


class _Buffer:
    """The chain in memory (preallocated to the step cap), with its save and check."""

    def __init__(self, size, walkers, ndim, settings, fingerprint):
        self.chain = np.empty((size, walkers, ndim))
        self.lps = np.empty((size, walkers))
        self.accepted = np.zeros(walkers, dtype=np.int64)
        self.n = 0
        self.settings = settings
        self.meta = {"format": CHAIN_FORMAT, "fingerprint": fingerprint,
                     "seed": int(settings.seed), "moves": settings.moves}

    def save(self, random_state):
        if self.settings.chain_path is not None and self.n > 0:
            save_chain(self.settings.chain_path, self.chain[: self.n], self.lps[: self.n],
                       self.accepted, random_state, self.meta)

    def check(self):
        n = self.n
        tau = integrated_time(self.chain[:n])
        ok = bool(n >= 2 and np.all(np.isfinite(tau))
                  and n > self.settings.tau_factor * np.max(tau))
        return ok, tau


def run_ensemble(log_prob, start, labels, settings, fingerprint, approx=None):
    """Run emcee's ensemble sampler until convergence or the step cap; save and resume.

    Parameters
    ----------
    log_prob : callable
        Vectorised log-probability, ``(n, P)`` -> ``(n,)``.
    start : callable
        ``start() -> (positions, log_probs)`` of a fresh run (``log_probs`` None: emcee
        computes them).
    labels : tuple of str
    settings : RunSettings
    fingerprint : dict
        What a saved chain must match (:func:`microfit.fitting._chain.fingerprint`).
    approx : Laplace, optional
        The Laplace approximation (needed by the ``"laplace-de"`` moves).

    Returns
    -------
    Run
    """
    import emcee
    from emcee.pbar import get_progress_bar

    walkers, steps = settings.walkers, settings.steps
    random_state = np.random.RandomState(settings.seed).get_state()
    path = settings.chain_path
    saved = load_chain(path, fingerprint) if path is not None and Path(path).exists() else None
    resumed = 0 if saved is None else len(saved.chain)
    buf = _Buffer(max(steps, resumed), walkers, len(labels), settings, fingerprint)
    if saved is not None:
        random_state = saved.random_state
        buf.chain[:resumed], buf.lps[:resumed], buf.accepted[:] = (
            saved.chain, saved.log_prob, saved.accepted)
        buf.n = resumed
        state = emcee.State(saved.chain[-1], log_prob=saved.log_prob[-1],
                            random_state=random_state)
    else:
        positions, log_probs = start()
        state = emcee.State(positions, log_prob=log_probs, random_state=random_state)

    converged, tau = buf.check()
    if buf.n < steps and not converged:
        sampler = emcee.EnsembleSampler(walkers, len(labels), log_prob, vectorize=True,
                                        moves=emcee_moves(settings.moves, approx))
        previous = np.array(state.coords)
        last_save = time.perf_counter()
        completed = False
        try:
            with get_progress_bar(settings.progress, steps - buf.n) as bar:
                for new in sampler.sample(state, iterations=steps - buf.n, store=False,
                                          skip_initial_state_check=resumed > 0):
                    n = buf.n
                    buf.chain[n], buf.lps[n] = new.coords, new.log_prob
                    # No move proposes the current position exactly: moved = accepted.
                    buf.accepted += np.any(new.coords != previous, axis=1)
                    previous = buf.chain[n]
                    random_state = new.random_state  # after a complete step
                    buf.n = n + 1
                    bar.update(1)
                    if buf.n % settings.check_every == 0:
                        converged, tau = buf.check()
                        if hasattr(bar, "set_postfix"):
                            bar.set_postfix(tau=f"{np.max(tau):.1f}",
                                            needs=int(settings.tau_factor * np.max(tau)) + 1)
                        if converged:
                            break
                        if time.perf_counter() - last_save >= settings.save_every:
                            buf.save(random_state)
                            last_save = time.perf_counter()
            completed = True
        finally:
            if not completed:  # interrupted: keep every step taken (atomically)
                buf.save(random_state)
        converged, tau = buf.check()
    buf.save(random_state)
    n = buf.n
    return Run(chain=buf.chain[:n], log_prob=buf.lps[:n], n=n, resumed=resumed,
               acceptance=buf.accepted / max(n, 1), tau=tau, converged=converged,
               walkers=walkers)


def reduce_run(run, labels, tau_factor, chain_path):
    """Burn-in ``2 max(tau)``, thinning ``min(tau) / 2``, the flat chain, and warnings."""
    n, tau, acc = run.n, run.tau, run.acceptance
    finite = bool(np.all(np.isfinite(tau)))
    burn = int(math.ceil(2.0 * np.max(tau))) if finite else n // 2
    if burn >= n:
        burn = n // 2
    thin = max(1, int(0.5 * np.min(tau))) if finite else 1
    flat = run.chain[burn::thin].reshape(-1, len(labels))
    warn = []
    if not run.converged:
        worst = int(np.nanargmax(tau)) if np.any(np.isfinite(tau)) else 0
        need = int(tau_factor * tau[worst]) + 1 if np.isfinite(tau[worst]) else "more"
        warn.append(
            f"posterior chain not converged: {n} steps is not more than {tau_factor:g} "
            f"autocorrelation times (tau = {tau[worst]:.1f} steps for {labels[worst]}, so "
            f"about {need} steps are needed); raise steps "
            + ("(the run resumes from chain_path)" if chain_path else
               "(pass chain_path to keep and resume the chain)")
        )
    mean_acc = float(np.mean(acc))
    if n > 0 and not 0.1 <= mean_acc <= 0.8:
        warn.append(f"mean acceptance fraction {mean_acc:.3f} is outside [0.1, 0.8]")
    stuck = int(np.sum(acc < 0.02)) if n >= 100 else 0
    if stuck:
        warn.append(f"{stuck} of {run.walkers} walkers accepted fewer than 2 % of their "
                    "proposals (stuck walkers bias the posterior)")
    return Reduced(flat, burn, thin, warn)
