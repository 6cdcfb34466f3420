"""Model comparison: fit a set of model variants to one table and rank them.

Which microfacet model describes a surface (GGX or Beckmann, isotropic or anisotropic, with or
without a diffuse lobe, which Fresnel) is a question the data can answer. :func:`compare` fits
every variant to the same table with the same loss and ranks them by the Bayesian information
criterion (Schwarz 1978), with the AIC (Akaike 1974) and a Laplace-approximation evidence
(MacKay 2003, ch. 28) beside it (:func:`microfit.fitting.report.fit_statistics` defines the
three). The verdict uses the BIC difference to the runner-up on the scale of Kass & Raftery
(1995): below 2 not worth more than a bare mention, 2-6 positive, 6-10 strong, above 10 very
strong evidence.

Variants are named ``NDF[-aniso][+diffuse][/FRESNEL]``, e.g. ``ggx``, ``beckmann-aniso+diffuse``,
``ggx/conductor``. The default set is GGX and Beckmann x isotropic and anisotropic x with and
without diffuse (8 variants, Schlick Fresnel).

References
----------
G. Schwarz, "Estimating the dimension of a model", Ann. Statist. 6(2), 461-464, 1978.
H. Akaike, "A new look at the statistical model identification", IEEE TAC 19(6), 1974.
R. E. Kass, A. E. Raftery, "Bayes Factors", J. Am. Stat. Assoc. 90(430), 773-795, 1995.
D. J. C. MacKay, *Information Theory, Inference, and Learning Algorithms*, CUP 2003, ch. 28.
"""

from __future__ import annotations

import math
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace

import jax

from .fresnel import FRESNELS
from .model import Model
from .ndf import NDFS

__all__ = ["Comparison", "RankedFit", "compare", "default_variants", "parse_variant", "rank",
           "variant_name"]

#: Kass & Raftery (1995): BIC difference -> strength of the evidence for the better model.
EVIDENCE_SCALE = ((2.0, "not worth more than a bare mention"), (6.0, "positive"),
                  (10.0, "strong"), (math.inf, "very strong"))


def variant_name(model: Model) -> str:
    """``NDF[-aniso][+diffuse][/FRESNEL]`` of a model (other options are not named)."""
    name = model.ndf + ("-aniso" if model.anisotropic else "")
    name += "+diffuse" if model.diffuse else ""
    return name + ("" if model.fresnel == "schlick" else f"/{model.fresnel}")


def parse_variant(text: str, **options) -> Model:
    """The model of a variant name (see :func:`variant_name`); ``options`` go to :class:`Model`.

    Raises
    ------
    ValueError
        An unknown NDF, suffix or Fresnel, naming the valid ones.
    """
    spec = text.strip().lower()
    spec, _, fresnel = spec.partition("/")
    diffuse = spec.endswith("+diffuse")
    spec = spec.removesuffix("+diffuse")
    anisotropic = spec.endswith("-aniso")
    ndf = spec.removesuffix("-aniso")
    if ndf not in NDFS or (fresnel and fresnel not in FRESNELS):
        raise ValueError(f"unknown model variant {text!r}; write NDF[-aniso][+diffuse][/FRESNEL] "
                         f"with NDF in {', '.join(NDFS)} and FRESNEL in {', '.join(FRESNELS)}, "
                         "e.g. 'ggx-aniso+diffuse' or 'beckmann/conductor'")
    return Model(ndf=ndf, anisotropic=anisotropic, diffuse=diffuse, fresnel=fresnel or "schlick",
                 **options)


def default_variants(fresnels=("schlick",), **options):
    """GGX and Beckmann x isotropic and anisotropic x without and with diffuse, per Fresnel."""
    return [Model(ndf=ndf, anisotropic=aniso, diffuse=diffuse, fresnel=fresnel, **options)
            for fresnel in fresnels for ndf in ("ggx", "beckmann")
            for aniso in (False, True) for diffuse in (False, True)]


@dataclass
class RankedFit:
    """One variant of a :class:`Comparison`: its fit and its criteria."""

    name: str
    model: Model
    result: object
    statistics: object
    delta_bic: float = 0.0
    delta_aic: float = 0.0
    delta_log_evidence: float = 0.0

    @property
    def bic(self):
        return self.statistics.bic

    @property
    def aic(self):
        return self.statistics.aic


@dataclass
class Comparison:
    """The variants ranked by BIC (best first) and the ones that could not be fitted."""

    ranking: list
    failed: list = field(default_factory=list)
    data: dict = field(default_factory=dict)

    @property
    def best(self) -> RankedFit:
        return self.ranking[0]

    def verdict(self) -> str:
        """One line: the preferred variant and how strongly the BIC prefers it."""
        if not self.ranking:
            return "no variant could be fitted"
        best = self.ranking[0]
        if len(self.ranking) == 1:
            return f"{best.name} is the only variant fitted"
        second = self.ranking[1]
        gap = second.delta_bic
        words = next(w for limit, w in EVIDENCE_SCALE if gap < limit)
        line = (f"{best.name} is preferred: delta BIC to the runner-up {second.name} = "
                f"{gap:.1f} ({words} evidence, Kass & Raftery 1995)")
        if not best.result.converged:
            line += "; but its fit did not converge: check it before trusting the ranking"
        return line

    def table(self) -> str:
        """The ranking as text (:func:`microfit.fitting.report.comparison_table`)."""
        from .fitting.report import comparison_table

        return comparison_table(self)

    def to_dict(self) -> dict:
        """The ``microfit.compare/1`` document: ``ranking`` best first, each with ``model``
        (as in ``microfit.fit/1``), ``bic``, ``aic``, ``delta_bic``, ``delta_aic``,
        ``log_evidence``, ``statistics`` and ``fit`` (the variant's ``microfit.fit/1``
        document)."""
        from .fitting.result import fit_to_dict

        ranking = []
        for r in self.ranking:
            doc = fit_to_dict(r.result)
            ranking.append({
                "name": r.name, "model": doc["model"], "bic": r.bic, "aic": r.aic,
                "delta_bic": r.delta_bic, "delta_aic": r.delta_aic,
                "log_evidence": r.statistics.log_evidence,
                "delta_log_evidence": r.delta_log_evidence,
                "converged": bool(r.result.converged),
                "statistics": asdict(r.statistics), "fit": doc,
            })
        return {"schema": "microfit.compare/1", "criterion": "bic", "verdict": self.verdict(),
                "data": dict(self.data), "ranking": ranking,
                "failed": [{"name": n, "message": m} for n, m in self.failed]}


def _as_variants(models):
    if models is None:
        models = default_variants()
    if isinstance(models, dict):
        items = list(models.items())
    else:
        items = [(m if isinstance(m, str) else variant_name(m),
                  parse_variant(m) if isinstance(m, str) else m) for m in models]
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate model variants: {names}")
    for name, model in items:
        if not isinstance(model, Model):
            raise TypeError(f"variant {name!r}: expected a microfit.Model, got "
                            f"{type(model).__name__}")
    if not items:
        raise ValueError("no model variants to compare")
    return items


#: Threads over the variants' families (each family compiles its own programs; XLA compiles
#: outside Python's lock): 2, or 1 on a one-core machine.
_COMPILE_THREADS = min(2, os.cpu_count() or 1)


def _family_key(model):
    """The variants that share compiled programs (:func:`microfit.fitting.shared_programs`):
    those equal but for anisotropy and the diffuse lobe."""
    return replace(model, anisotropic=True, diffuse=True)


def compare(table, models=None, *, loss="log", fix=None, progress=False, **fit_options):
    """Fit each model variant to ``table`` and rank the variants by BIC.

    Parameters
    ----------
    table : MeasurementTable
    models : sequence of Model or variant names, or dict name -> Model, optional
        Default: :func:`default_variants` (GGX and Beckmann x isotropic and anisotropic x
        with and without diffuse).
    loss : str
        The loss of every fit (criteria are comparable only under one loss).
    fix : dict, optional
        Parameters held fixed where a variant has them (e.g. ``{"f0": 0.04}``).
    progress : bool
        A tqdm progress bar over the variants (with ETA).
    **fit_options
        Passed to :func:`microfit.fit` (``solver``, ``starts``, ``seed`` ...).

    Returns
    -------
    Comparison
        ``ranking`` best first (lowest BIC); a variant whose fit raised is listed in
        ``failed`` with its message, never silently dropped.

    Notes
    -----
    The variants of one NDF (and Fresnel, masking) run the compiled programs of their
    family, the anisotropic model with a diffuse lobe (:func:`microfit.fitting.shared_programs`;
    answers equal to rounding), and the families are fitted side by side in two threads, so a
    first compare of the 8 default variants compiles 6 programs, not 18.

    Examples
    --------
    >>> cmp = compare(table, ["ggx", "beckmann", "ggx-aniso"])  # doctest: +SKIP
    >>> print(cmp.table())  # doctest: +SKIP
    """
    from .fitting import ConvergenceWarning, fit, shared_programs
    from .fitting.report import fit_statistics

    items = _as_variants(models)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(items), desc="compare", unit="fit")

    def fit_one(name, model):
        names = set(model.param_names) | set(model.optional_param_names)
        own_fix = {k: v for k, v in (fix or {}).items() if k in names} or None
        try:
            return fit(table, model, loss=loss, fix=own_fix, **fit_options), None
        except (ValueError, RuntimeError) as err:
            return None, str(err)
        finally:
            if bar is not None:
                bar.update(1)

    x64 = bool(jax.config.jax_enable_x64)  # (a thread starts with JAX's defaults)

    def fit_family(members):
        # The variants of one family run its programs (microfit.fitting.shared_programs).
        with jax.enable_x64(x64), shared_programs():
            return [(i, fit_one(name, model)) for i, (name, model) in members]

    families = {}
    for i, item in enumerate(items):
        families.setdefault(_family_key(item[1]), []).append((i, item))
    outcomes = {}
    try:
        with warnings.catch_warnings():
            # Non-convergence is reported in the ranking (and the verdict), not warned once
            # per variant.
            warnings.simplefilter("ignore", ConvergenceWarning)
            groups = list(families.values())
            workers = min(len(groups), _COMPILE_THREADS)
            if workers > 1:  # families compile (and fit) side by side
                with ThreadPoolExecutor(workers) as pool:
                    done = list(pool.map(fit_family, groups))
            else:
                done = [fit_family(group) for group in groups]
        for group in done:
            outcomes.update(group)
    finally:
        if bar is not None:
            bar.close()
    fitted, failed = [], []
    for i, (name, model) in enumerate(items):  # in the order asked for
        result, error = outcomes[i]
        if result is None:
            failed.append((name, error))
        else:
            fitted.append(RankedFit(name, model, result, fit_statistics(result)))
    return rank(fitted, failed, table)


def rank(fitted, failed, table):
    """A :class:`Comparison` of fitted variants: sorted by BIC, deltas to the best.

    Parameters
    ----------
    fitted : list of RankedFit
        Fits of one table with one loss (their criteria are comparable).
    failed : list of (name, message)
    table : MeasurementTable
    """
    fitted = sorted(fitted, key=lambda r: r.bic if math.isfinite(r.bic) else math.inf)
    if fitted:
        bic0 = fitted[0].bic
        aic0 = min(r.aic for r in fitted)
        finite_z = [r.statistics.log_evidence for r in fitted
                    if math.isfinite(r.statistics.log_evidence)]
        z0 = max(finite_z) if finite_z else math.nan
        for r in fitted:
            r.delta_bic = r.bic - bic0
            r.delta_aic = r.aic - aic0
            r.delta_log_evidence = r.statistics.log_evidence - z0
    data = {"path": getattr(table, "path", None), "sha256": getattr(table, "sha256", None),
            "n_samples": table.n_samples, "channels": list(table.channels)}
    return Comparison(ranking=fitted, failed=list(failed), data=data)
