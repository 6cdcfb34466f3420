"""Posterior sampling of a fitted :class:`microfit.Model` with emcee: the API (the result,
:class:`Posterior`, and its summaries are :mod:`.posterior_result`'s).

emcee's ensemble sampler (Foreman-Mackey et al. 2013) explores the posterior of the free
parameters, by default with a mixture of independence proposals from the Laplace
approximation and differential-evolution moves (ter Braak 2006; the affine-invariant stretch
move of Goodman & Weare 2010 is selectable). All walkers of one emcee call are
evaluated by a single jitted, vmapped JAX log-probability (``vectorize=True``): the
per-channel residuals come from the least-squares residual of :mod:`microfit.fitting._residual`
(so the likelihood matches the fit's loss exactly) and are reduced per channel as 1-D sums.
The executable is compiled once per configuration and table shape (:data:`COMPILE_STATS`
counts compilations); emcee's half-ensemble batches are evaluated in blocks of a fixed size,
so the whole run, the initial state included, uses one shape.

The parts: :mod:`._prior` (supports and densities), :mod:`._logprob` (the target and its
compiled log-probability), :mod:`._ensemble` (walker start, run loop, convergence, thinning),
:mod:`._chain` (the chain file).

Parameter space
    The sampler works on the constrained parameters themselves, with hard bounds: a proposal
    outside the bounds has log-probability ``-inf``. So the default prior, "uniform within
    the bounds", needs no Jacobian; sampling the unconstrained ``z`` of the MINUIT transforms
    (:mod:`microfit.params`) would need the log-Jacobian ``log|dp/dz|``, which diverges at the
    bounds of that periodic map. The rotation of an anisotropic model (pi-periodic) is
    sampled in the window ``[r - pi/2, r + pi/2]`` centred on the least-squares value ``r``,
    and, when ``alpha_x``, ``alpha_y`` and ``rotation`` are all free, ``alpha_x >= alpha_y``
    (``(ax, ay, r)`` and ``(ay, ax, r + pi/2)`` are the same BRDF): the two restrictions
    select one copy of the otherwise periodic, label-switching posterior.

Likelihood
    With the per-sample, per-channel residual ``r`` of the loss (:mod:`microfit.fitting.losses`;
    for the default ``"log"`` loss the log residual, divided by the relative ``sigma / y`` of
    the table when it carries ``sigma``) and a residual scale ``s``:

    * ``"gaussian"``: ``log L = -sum(r^2) / (2 s^2) - n log s``;
    * ``"student-t"`` with ``df = nu``: ``log L = -(nu + 1)/2 sum(log(1 + r^2/(nu s^2))) - n log s``
      (heavy tails for outliers; the default for a fit with the ``"robust"`` loss).

    ``s = 1`` when the table's sigma is used (``sigma="table"``), a known value
    (``sigma=0.03``), or a nuisance parameter sampled with the model parameters
    (``sigma="nuisance"``, Jeffreys prior ``1/s``): the residual scale when the table has no
    sigma, a sigma-inflation factor when it has.

Convergence
    The integrated autocorrelation time ``tau`` of every parameter is estimated with emcee's
    implementation of Sokal's automatic window (Sokal 1997; ``c = 5``) every
    ``check_every`` steps. The run stops when the chain is longer than ``tau_factor`` (50)
    times the largest ``tau``, or at the step cap; the burn-in is ``2 max(tau)`` and the
    thinning ``min(tau) / 2``, as emcee's documentation recommends. Walkers start from the
    Laplace approximation, and the default moves draw from it (:mod:`._ensemble`). A chain
    that did not converge is never reported silently:
    :class:`~microfit.fitting.lsq.ConvergenceWarning` is raised as a warning and
    ``diagnostics["converged"]`` is false.

Precision
    ``dtype="auto"`` (default) evaluates the BRDF inside the log-probability in float32 for
    tables of :data:`FLOAT32_ROWS` rows or more, in float64 below (``"float64"``,
    ``"float32"`` force one). float32 runs about twice as fast on XLA:CPU; its
    log-probabilities differ from float64 by a few 1e-3 and move posterior means by less than
    1e-3 posterior standard deviations (``benchmarks/results/posterior.md``).

Nothing lost
    With ``chain_path`` the chain (every step, the log-probabilities, the acceptance counts
    and emcee's random state) is written atomically to an ``.npz`` file, periodically, at the
    end and when the run is interrupted; calling again with the same arguments resumes from
    it, bit for bit as if never interrupted.

References
----------
C. J. F. ter Braak, "A Markov Chain Monte Carlo version of the genetic algorithm Differential
Evolution", Statistics and Computing 16, 239-249, 2006.
J. Goodman, J. Weare, "Ensemble samplers with affine invariance", Comm. App. Math. Comp. Sci.
5(1), 65-80, 2010.
D. Foreman-Mackey, D. W. Hogg, D. Lang, J. Goodman, "emcee: The MCMC Hammer", PASP 125, 306,
2013.
A. D. Sokal, "Monte Carlo Methods in Statistical Mechanics: Foundations and New Algorithms",
in Functional Integration, Springer, 1997 (integrated autocorrelation time, automatic window).
H. Jeffreys, *Theory of Probability*, 1961 (the ``1/s`` prior of a scale).
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from ..data import MeasurementTable
from ..model import Model
from ._chain import CHAIN_FORMAT, fingerprint
from ._ensemble import (MOVES, RunSettings, initial_positions, laplace_approximation,
                        reduce_run, run_ensemble)
from ._logprob import COMPILE_STATS, LIKELIHOODS, batched, build_target
from ._prior import NUISANCE, PRIORS
from ._layout import as_fixed
from .losses import LOSSES
from .lsq import ConvergenceWarning
from .lsq import fit as least_squares_fit
from .posterior_result import Posterior as Posterior  # the result type and its summary
from .posterior_result import summarise, summary_stats

__all__ = [
    "sample_posterior",
    "Posterior",
    "LIKELIHOODS",
    "PRIORS",
    "MOVES",
    "CHAIN_FORMAT",
    "COMPILE_STATS",
]

#: ``dtype="auto"`` evaluates the log-probability in float32 from this many table rows on.
FLOAT32_ROWS = 4096

# ---------------------------------------------------------------------- the API
def sample_posterior(
    table,
    model,
    fit_result=None,
    *,
    walkers=32,
    steps=5000,
    seed=0,
    progress=True,
    chain_path=None,
    prior=None,
    likelihood=None,
    sigma=None,
    df=4.0,
    fix=None,
    loss=None,
    log_floor=None,
    dtype="auto",
    tau_factor=50.0,
    check_every=50,
    save_every=10.0,
    init_scale=1.0,
    moves="laplace-de",
):
    """Sample the posterior of ``model``'s free parameters given ``table`` with emcee.

    Parameters
    ----------
    table : MeasurementTable
    model : Model
    fit_result : FitResult, optional
        The least-squares fit to start from (its loss and fixed parameters are used);
        default: :func:`microfit.fit` is run first (with ``loss`` and ``fix``).
    walkers : int
        Ensemble size (at least twice the number of sampled entries).
    steps : int
        Step cap: the total chain length, a chain resumed from ``chain_path`` included. The
        run stops earlier once the chain is longer than ``tau_factor`` autocorrelation times.
    seed : int
        Seeds the initial positions and emcee's random state (a resumed chain continues
        with its saved random state).
    progress : bool or str
        emcee's (tqdm) progress bar; ``"notebook"`` for Jupyter.
    chain_path : str or Path, optional
        ``.npz`` file the chain is saved to (atomically, every ``save_every`` seconds, at the
        end and on interruption) and resumed from when it exists.
    prior : dict, optional
        Per free parameter (and ``"sigma"`` for the nuisance scale): ``"uniform"`` (default:
        uniform within the bounds), ``"log-uniform"`` (density ``1/p``, e.g. for ``alpha``;
        the default of ``"sigma"``), ``("uniform", lower, upper)``,
        ``("log-uniform", lower, upper)`` or ``("normal", mean, sd)`` (truncated to the
        bounds; e.g. ``{"f0": ("normal", 0.04, 0.01)}``). Colour values: scalars or one per
        channel.
    likelihood : {"gaussian", "student-t"}, optional
        Noise model of the residuals; default Gaussian, Student-t for the ``"robust"`` loss.
    sigma : None, "table", "nuisance" or float
        Residual scale: the table's sigma (the default when it has one), a nuisance parameter
        sampled with the others (the default otherwise), or a known value in residual units
        (e.g. the log-space sigma of the ``"log"`` loss). The loss's residual already divides
        by the table's sigma when the table has one; a nuisance or known scale then multiplies
        it (a sigma-inflation factor).
    df : float
        Degrees of freedom of the Student-t likelihood.
    fix : dict, optional
        Fixed parameters (only without ``fit_result``; with it, the fit's are used).
    loss : str, optional
        The residual (:mod:`microfit.fitting.losses`); default the fit's, or ``"log"``.
    log_floor : float or array, optional
        ``eps`` of the log residual, as in :func:`microfit.fit`.
    dtype : {"auto", "float64", "float32"}
        Precision of the log-probability's BRDF evaluation; ``"auto"``: float32 for tables
        of at least :data:`FLOAT32_ROWS` rows (twice as fast there; it moves posterior means
        by less than 1e-3 posterior standard deviations, ``benchmarks/results/posterior.md``),
        float64 below.
    tau_factor : float
        Convergence: chain length > ``tau_factor`` times the largest autocorrelation time.
    check_every : int
        Steps between convergence checks (and possible saves).
    save_every : float
        Minimum seconds between periodic saves of the chain.
    init_scale : float
        Walkers start at ``N(p_lsq, init_scale^2 C_laplace)`` restricted to the bounds.
    moves : {"laplace-de", "de", "de-snooker", "stretch"}
        emcee's moves. ``"laplace-de"`` (default): half the steps propose independent draws
        from a Student-t around the least-squares fit with the Laplace covariance (nearly
        independent successive states on a near-Gaussian posterior), half are differential
        evolution (which follows the posterior where the Laplace approximation does not);
        ``"de"``: differential evolution alone; ``"de-snooker"``: with snooker updates;
        ``"stretch"``: the affine-invariant stretch move. Autocorrelation times on a 6-
        parameter anisotropic fit: about 5, 17, 20 and 60 steps
        (``benchmarks/results/posterior.md``).

    Returns
    -------
    Posterior

    Warns
    -----
    ConvergenceWarning
        When the chain is not longer than ``tau_factor`` autocorrelation times at the step
        cap, or when the acceptance fraction is suspicious.

    Raises
    ------
    ValueError
        Bad arguments, a ``fit_result`` of another table, or a ``chain_path`` holding the
        chain of a different problem (or a damaged chain file).

    References
    ----------
    Goodman & Weare 2010 (the stretch move); ter Braak 2006, ter Braak & Vrugt 2008
    (differential evolution, snooker); Foreman-Mackey et al. 2013 (emcee); Sokal 1997
    (autocorrelation time).

    Examples
    --------
    >>> post = sample_posterior(table, model, fit_result, steps=2000, progress=False)  # doctest: +SKIP
    >>> post.summary["alpha"]["median"], post.interval("alpha", 0.9)  # doctest: +SKIP
    """
    t_start = time.perf_counter()
    _check_arguments(table, model, dtype, moves, walkers=walkers, steps=steps,
                     check_every=check_every)
    if dtype == "auto":
        dtype = "float32" if table.n_samples >= FLOAT32_ROWS else "float64"
    settings = RunSettings(walkers=int(walkers), steps=int(steps), seed=seed,
                           progress=progress, chain_path=chain_path,
                           tau_factor=tau_factor, check_every=int(check_every),
                           save_every=save_every, moves=moves)
    fit_result, loss, fix = _resolve_fit(table, model, fit_result, loss, fix, seed)
    fixed = as_fixed(model, fix, table.n_channels)
    target = build_target(table, model, fit_result, loss, fixed, prior, likelihood, sigma, df,
                          log_floor, dtype)
    if settings.walkers < 2 * target.ndim:
        raise ValueError(f"walkers={walkers} is fewer than twice the {target.ndim} sampled "
                         f"entries ({', '.join(target.labels)}); use at least "
                         f"{2 * target.ndim}")
    compile_before = COMPILE_STATS["seconds"]
    log_prob = batched(target, (settings.walkers + 1) // 2)
    rng = np.random.default_rng(seed)
    run = run_ensemble(
        log_prob,
        lambda: initial_positions(target, fit_result, settings.walkers, rng, log_prob,
                                  init_scale),
        target.labels, settings, fingerprint(target, table, settings.walkers, dtype),
        approx=laplace_approximation(target, fit_result))
    reduced = reduce_run(run, target.labels, tau_factor, chain_path)
    for message in reduced.warnings:
        warnings.warn(message, ConvergenceWarning, stacklevel=2)
    diagnostics = _diagnostics(target, settings, run, reduced, dtype)
    diagnostics.update(log_prob_calls=int(log_prob.calls), log_prob_s=float(log_prob.seconds),
                       compile_time_s=float(COMPILE_STATS["seconds"] - compile_before))
    post = Posterior(
        summary={}, diagnostics=diagnostics, chain=reduced.flat, labels=target.labels,
        full_chain=run.chain, log_probs=run.log_prob, tau=np.asarray(run.tau),
        burn_in=reduced.burn_in, thin=reduced.thin, fit_result=fit_result, model=model,
        fixed=fixed, layout=target.layout, log_prob=log_prob,
    )
    post.summary = summarise(post, model, target.layout)
    if target.nuisance:
        diagnostics["nuisance"] = {NUISANCE: summary_stats(post.samples(NUISANCE))}
    diagnostics["wall_time_s"] = time.perf_counter() - t_start
    return post


def _check_arguments(table, model, dtype, moves, **counts):
    """Type and range checks of :func:`sample_posterior`'s arguments."""
    if not isinstance(table, MeasurementTable):
        raise TypeError(f"table must be a MeasurementTable, got {type(table).__name__}")
    if not isinstance(model, Model):
        raise TypeError(f"model must be a microfit.Model, got {type(model).__name__}")
    if dtype not in ("auto", "float64", "float32"):
        raise ValueError(f"unknown dtype {dtype!r}; valid: 'auto', 'float64', 'float32'")
    if moves not in MOVES:
        raise ValueError(f"unknown moves {moves!r}; valid: " + ", ".join(map(repr, MOVES)))
    minimum = {"walkers": 2, "steps": 1, "check_every": 1}
    for name, value in counts.items():
        if isinstance(value, bool) or int(value) != value or value < minimum[name]:
            raise ValueError(f"{name} must be an integer >= {minimum[name]}, got {value!r}")


def _resolve_fit(table, model, fit_result, loss, fix, seed):
    """The least-squares fit to start from, its loss and its fixed parameters.

    Without ``fit_result`` the fit is run; with it, ``loss`` and ``fix`` must agree with the
    fit's, and the fit must be of this ``table`` and ``model``.
    """
    if fit_result is None:
        loss = "log" if loss is None else loss
        fit_result = least_squares_fit(table, model, loss=loss, fix=fix, seed=seed)
    else:
        if fit_result.model != model:
            raise ValueError(f"fit_result is a fit of {fit_result.model!r}, not of {model!r}")
        n_fit = fit_result.data.get("n_samples")
        sha = fit_result.data.get("sha256")
        if n_fit is not None and n_fit != table.n_samples or (
            sha is not None and table.sha256 is not None and sha != table.sha256
        ):
            raise ValueError("fit_result is a fit of another table "
                             f"({n_fit} samples, sha256 {sha}); fit this one first")
        fit_loss = fit_result.diagnostics.loss or "log"
        if loss is not None and loss != fit_loss:
            raise ValueError(f"loss={loss!r} but fit_result was fitted with loss={fit_loss!r}")
        loss = fit_loss
        fit_fixed = {n: fit_result.params[n] for n in fit_result.fixed}
        if fix is not None and set(fix) != set(fit_fixed):
            raise ValueError(f"fix={sorted(fix)} but fit_result fixed {sorted(fit_fixed)}")
        fix = fit_fixed
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; valid: {', '.join(map(repr, LOSSES))}")
    return fit_result, loss, fix


_MOVE_NAMES = {"laplace-de": "Laplace independence proposal 50 % + differential evolution 50 %",
               "de-snooker": "differential evolution 80 % + snooker 20 %",
               "de": "differential evolution", "stretch": "stretch move"}


def _diagnostics(target, settings, run, reduced, dtype):
    """The JSON-able diagnostics of a run."""
    import emcee

    tau = run.tau
    acc = run.acceptance
    space = "constrained values, hard bounds"
    if "rotation" in target.layout.names:
        space += "; rotation in a window of width pi centred on the fit"
    if target.ordered is not None:
        space += "; alpha_x >= alpha_y"
    return {
        "sampler": f"emcee {emcee.__version__} EnsembleSampler "
                   f"({_MOVE_NAMES[settings.moves]}, vectorize=True)",
        "moves": settings.moves,
        "walkers": settings.walkers,
        "n_steps": int(run.n),
        "n_steps_resumed": int(run.resumed),
        "step_cap": settings.steps,
        "converged": bool(run.converged),
        "tau": {label: float(t) for label, t in zip(target.labels, tau)},
        "tau_max": float(np.max(tau)) if np.all(np.isfinite(tau)) else float("nan"),
        "tau_factor": float(settings.tau_factor),
        "burn_in": int(reduced.burn_in),
        "thin": int(reduced.thin),
        "n_samples": int(len(reduced.flat)),
        "acceptance_fraction": float(np.mean(acc)),
        "acceptance_min": float(np.min(acc)),
        "acceptance_max": float(np.max(acc)),
        "warnings": reduced.warnings,
        "likelihood": target.likelihood,
        "df": target.df if target.likelihood == "student-t" else None,
        "loss": target.loss,
        "sigma": target.sigma_mode,
        "sigma_known": target.s_known if target.sigma_mode == "known" else None,
        "priors": target.prior_doc,
        "parameter_space": space,
        "dtype": dtype,
        "seed": int(settings.seed),
        "chain_path": None if settings.chain_path is None else str(settings.chain_path),
    }
