"""The result of :func:`~.posterior.sample_posterior`: the :class:`Posterior` (samples,
summaries, diagnostics) and the summary statistics of its parameters."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model import Model
from ..params import SPECS
from ._derived import derived_names, derived_source, derived_values
from ._layout import Layout
from ._prior import NUISANCE

__all__ = ["QUANTILES", "Posterior", "summary_stats", "summarise"]

#: Quantiles of the summary (``q05``, ``q16``, ``q84``, ``q95``).
QUANTILES = {"q05": 0.05, "q16": 0.16, "q84": 0.84, "q95": 0.95}


# ---------------------------------------------------------------------- summaries
def summary_stats(samples):
    """Median, mean, std and the 5/16/84/95 % quantiles along axis 0 (lists for colours)."""
    samples = np.asarray(samples, dtype=np.float64)
    out = {
        "median": np.median(samples, axis=0),
        "mean": np.mean(samples, axis=0),
        "std": np.std(samples, axis=0, ddof=1) if len(samples) > 1 else np.zeros(samples.shape[1:]),
    }
    for key, q in QUANTILES.items():
        out[key] = np.quantile(samples, q, axis=0)
    return {k: (v.tolist() if np.ndim(v) else float(v)) for k, v in out.items()}


# ---------------------------------------------------------------------- the result
@dataclass
class Posterior:
    """Samples of the posterior of a model's free parameters, with summaries and diagnostics.

    Attributes
    ----------
    summary : dict
        ``{NAME: {"median", "mean", "std", "q05", "q16", "q84", "q95"}}`` for every free
        parameter and its derived ones, keyed like :attr:`FitResult.params` (``alpha_x``,
        ``alpha_y`` also for isotropic models, perceptual ``roughness``...; lists for colour
        parameters). Fixed parameters have no entry. What :attr:`FitResult.posterior` and the
        JSON export's ``parameters.NAME.posterior`` hold.
    diagnostics : dict
        JSON-able: ``tau`` per entry, ``acceptance_fraction``, ``n_steps``, ``burn_in``,
        ``thin``, ``converged``, ``warnings``, the likelihood, priors, timings; ``nuisance``
        holds the summary of the residual scale when it was sampled.
    chain : ndarray (M, P)
        The flat chain after burn-in and thinning, constrained values, columns ``labels``.
    labels : tuple of str
        Column labels (``"alpha"``, ``"f0[0]"``, ..., ``"sigma"`` for the nuisance scale).
    full_chain : ndarray (n_steps, walkers, P)
        Every step of every walker.
    log_probs : ndarray (n_steps, walkers)
    tau : ndarray (P,)
        Integrated autocorrelation times, in steps.
    fit_result : FitResult
        The least-squares fit the walkers started from.
    log_prob : callable
        The batched log-posterior, ``(n, P)`` positions -> ``(n,)`` (what emcee called).
    """

    summary: dict
    diagnostics: dict
    chain: np.ndarray
    labels: tuple
    full_chain: np.ndarray
    log_probs: np.ndarray
    tau: np.ndarray
    burn_in: int
    thin: int
    fit_result: object
    model: Model
    fixed: dict
    layout: Layout
    log_prob: object = field(repr=False, default=None)

    @property
    def converged(self) -> bool:
        return bool(self.diagnostics.get("converged", False))

    @property
    def acceptance_fraction(self) -> float:
        return float(self.diagnostics.get("acceptance_fraction", float("nan")))

    def samples(self, name=None):
        """Flat samples of one parameter (free or derived), or the flat chain (``name=None``).

        Shapes: ``(M,)`` for scalars, ``(M, C)`` for colour parameters.
        """
        if name is None:
            return self.chain
        if name == NUISANCE and NUISANCE in self.labels:
            return self.chain[:, self.labels.index(NUISANCE)]
        derived = derived_source(self.model, name)
        if derived is not None:
            return derived_values(self.model, name, self.samples(derived[0]))
        if name not in self.layout.names:
            known = list(self.summary) + ([NUISANCE] if NUISANCE in self.labels else [])
            raise KeyError(f"{name!r} was not sampled; sampled: {', '.join(known)}")
        idx = [i for i, entry in enumerate(self.layout.entry_names) if entry == name]
        values = self.chain[:, idx]
        return values if SPECS[name].colour else values[:, 0]

    def interval(self, name, level=0.9):
        """The equal-tailed ``level`` credible interval of a parameter: ``(lower, upper)``."""
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level!r}")
        values = self.samples(name)
        tail = 0.5 * (1.0 - level)
        return np.quantile(values, tail, axis=0), np.quantile(values, 1.0 - tail, axis=0)

    def param_draws(self, n=200, seed=0):
        """``n`` posterior draws as a list of :meth:`Model.eval` parameter dicts (fixed ones
        included), e.g. to draw credible bands of the BRDF."""
        rng = np.random.default_rng(seed)
        rows = rng.choice(len(self.chain), size=min(n, len(self.chain)), replace=False)
        out = []
        for row in self.chain[rows]:
            params = {k: np.asarray(v, float) for k, v in self.fixed.items()}
            for name, value in self.layout.split(row[: self.layout.size]).items():
                params[name] = np.asarray(value, float)
            out.append(params)
        return out


def summarise(post_like, model, layout):
    """:func:`summary_stats` of every sampled parameter and its derived entries (those of an
    isotropic ``alpha`` right after it)."""
    summary = {}
    order = list(layout.names)
    derived = [n for n in derived_names(model) if derived_source(model, n)[0] in order]
    at = order.index("alpha") + 1 if "alpha" in order else len(order)
    order[at:at] = derived
    for name in order:
        summary[name] = summary_stats(post_like.samples(name))
    return summary
