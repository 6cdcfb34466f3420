"""The result of a fit: parameters, standard errors, covariance, diagnostics.

Also the conversion of a result to the ``microfit.fit/1`` document (a dict) and back
(:func:`fit_to_dict`, :func:`fit_from_dict`, :func:`load_fit`); :mod:`microfit.io.fit_json`
turns documents into JSON and back (validated), and never imports this package.
"""

from __future__ import annotations

import math
import platform
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np

from ..model import Model
from ..params import SPECS
from ..solve import wrap_rotation
from ._derived import add_derived, derived_names, derived_source
from .diagnostics import FitDiagnostics, as_diagnostics

__all__ = ["FitResult", "fit_to_dict", "fit_from_dict", "load_fit"]


@dataclass
class FitResult:
    """A fitted model.

    Attributes
    ----------
    model : Model
    params : dict of name -> ndarray
        Every parameter of the model (free and fixed) plus derived ones: ``alpha_x`` and
        ``alpha_y`` for isotropic models too (equal to ``alpha``), and perceptual
        ``roughness`` (``roughness_x``/``roughness_y`` when anisotropic) under the model's
        ``roughness_convention``.
    stderr : dict of name -> ndarray
        Laplace standard errors (0 for fixed parameters), derived ones by the delta method.
    covariance : ndarray (P, P)
        Covariance of the free parameters, in the order of ``covariance_names``.
    covariance_names : tuple of str
        One label per free entry, e.g. ``"alpha"``, ``"f0[0]"``.
    fixed : tuple of str
    diagnostics : FitDiagnostics
        ``converged``, ``message``, ``steps``, ``residual_rms``, ``wall_time_s``,
        ``compile_time_s``, ``starts`` (the multi-start runs) and more, as attributes (also
        a mapping, for code written against the dict it was; a dict given here is
        converted).
    data : dict
        ``path``, ``sha256``, ``n_samples``, ``channels`` of the fitted table.
    """

    model: Model
    params: dict
    stderr: dict
    covariance: np.ndarray
    covariance_names: tuple
    fixed: tuple = ()
    diagnostics: FitDiagnostics = field(default_factory=FitDiagnostics)
    data: dict = field(default_factory=dict)
    posterior: dict | None = None

    def __post_init__(self):
        self.diagnostics = as_diagnostics(self.diagnostics)

    @property
    def correlation(self):
        """Correlation matrix of the free parameters."""
        sd = np.sqrt(np.clip(np.diag(self.covariance), 0, None))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(sd, sd)

    @property
    def converged(self) -> bool:
        return bool(self.diagnostics.converged)

    def model_params(self):
        """The parameter pytree for :meth:`Model.eval` (float64 arrays)."""
        import jax.numpy as jnp

        names = self.model.param_names + self.model.optional_param_names
        return {k: jnp.asarray(v) for k, v in self.params.items() if k in names}

    def eval(self, wi, wo):
        """The fitted BRDF at ``(wi, wo)``."""
        return self.model.eval(self.model_params(), wi, wo)

    def to_json(self, path, force=False):
        """Write the documented ``microfit.fit/1`` JSON (atomically, never over an existing
        file unless ``force``; see :mod:`microfit.io.fit_json`)."""
        from ..io.fit_json import write_fit_document

        write_fit_document(fit_to_dict(self), path, force=force)

    @classmethod
    def build(cls, model, layout, z, cov, fixed, table, diagnostics, values=None):
        """Assemble a result from the solver's unconstrained solution ``z``.

        ``values`` (optional) are the constrained free parameters, if already computed.
        """
        import jax.numpy as jnp

        with np.errstate(invalid="ignore"):
            sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        params, stderr = {}, {}
        start = 0
        if values is None:
            values = layout.unpack(jnp.asarray(z), {})
        for name, size in zip(layout.names, layout.sizes):
            value = np.asarray(values[name], dtype=np.float64)
            err = sd[start : start + size]
            params[name] = value if SPECS[name].colour else float(value)
            stderr[name] = err.copy() if SPECS[name].colour else float(err[0])
            start += size
        for name, value in fixed.items():
            params[name] = value.copy() if SPECS[name].colour else float(value)
            stderr[name] = np.zeros_like(value) if SPECS[name].colour else 0.0
        cov = np.asarray(cov)
        labels = layout.labels
        free_axes = {"alpha_x", "alpha_y", "rotation"} <= set(layout.names)
        if model.anisotropic and free_axes and params["alpha_x"] < params["alpha_y"]:
            # (alpha_x, alpha_y, rotation) and (alpha_y, alpha_x, rotation + pi/2) are the same
            # BRDF; report the representative with alpha_x >= alpha_y (x = the lobe's long axis).
            params["alpha_x"], params["alpha_y"] = params["alpha_y"], params["alpha_x"]
            stderr["alpha_x"], stderr["alpha_y"] = stderr["alpha_y"], stderr["alpha_x"]
            params["rotation"] = params["rotation"] + 0.5 * math.pi
            perm = list(range(len(labels)))
            i, j = labels.index("alpha_x"), labels.index("alpha_y")
            perm[i], perm[j] = j, i
            cov = cov[np.ix_(perm, perm)]
        if "rotation" in params:
            params["rotation"] = float(wrap_rotation(params["rotation"]))
        add_derived(model, params, stderr)
        data = {
            "path": table.path,
            "sha256": table.sha256,
            "n_samples": table.n_samples,
            "channels": list(table.channels),
        }
        return cls(
            model=model,
            params=params,
            stderr=stderr,
            covariance=cov,
            covariance_names=labels,
            fixed=tuple(fixed),
            diagnostics=diagnostics,
            data=data,
        )

    def summary(self) -> str:
        """The fit report (:func:`microfit.fitting.report.report`)."""
        from .report import report

        return report(self)

    report = summary


# ---------------------------------------------------------------------- documents
def _software():
    """Versions of the running code (``microfit`` its own: installed metadata can be stale
    in a source checkout)."""
    from .. import __version__

    out = {"python": platform.python_version(), "microfit": __version__}
    for package in ("jax", "jaxlib", "optimistix", "numpy"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = None
    return out


def fit_to_dict(result):
    """The ``microfit.fit/1`` document of ``result`` as a dict (numpy values; the writer of
    :mod:`microfit.io.fit_json` makes it JSON)."""
    from ..io.fit_json import CONVENTIONS, SCHEMA

    model = result.model
    derived = derived_names(model)
    params = {}
    for name, value in result.params.items():
        # A derived entry is fixed when the parameter it is derived from is.
        source = derived_source(model, name)
        entry = {
            "value": value,
            "stderr": result.stderr.get(name),
            "fixed": name in result.fixed or (source is not None and source[0] in result.fixed),
            "derived": name in derived,
        }
        if not name.startswith("roughness"):
            spec = SPECS[name if name in SPECS else "alpha"]
            entry["lower"], entry["upper"] = spec.lower, spec.upper
        if result.posterior and name in result.posterior:
            entry["posterior"] = result.posterior[name]
        params[name] = entry
    return {
        "schema": SCHEMA,
        "conventions": CONVENTIONS,
        "model": {
            "ndf": model.ndf,
            "anisotropic": model.anisotropic,
            "masking": model.masking,
            "fresnel": model.fresnel,
            "diffuse": model.diffuse,
            "multiscatter": model.multiscatter,
            "roughness_convention": model.roughness_convention,
        },
        "parameters": params,
        "covariance": {
            "names": list(result.covariance_names),
            "matrix": result.covariance,
            "correlation": result.correlation,
        },
        "fit": result.diagnostics.to_dict(),
        "data": dict(result.data),
        "software": _software(),
    }


def _number(value):
    """A document's number or list of numbers as float / float64 array (null is NaN)."""
    if isinstance(value, list):
        return np.array([np.nan if v is None else v for v in value], dtype=float)
    return np.nan if value is None else float(value)


def fit_from_dict(doc):
    """The :class:`FitResult` of a validated ``microfit.fit/1`` document (a dict, as
    :func:`microfit.io.fit_json.read_fit_document` returns it)."""
    entries = doc["parameters"]
    cov = doc["covariance"]
    n = len(cov["names"])
    matrix = np.array([[np.nan if v is None else v for v in row] for row in cov["matrix"]],
                      dtype=float).reshape(n, n)
    posterior = {k: e["posterior"] for k, e in entries.items() if "posterior" in e}
    return FitResult(
        model=Model(**doc["model"]),
        params={k: _number(e["value"]) for k, e in entries.items()},
        stderr={k: _number(e["stderr"]) for k, e in entries.items()},
        covariance=matrix,
        covariance_names=tuple(cov["names"]),
        fixed=tuple(k for k, e in entries.items() if e["fixed"] and not e["derived"]),
        diagnostics=FitDiagnostics.from_dict(doc["fit"]),
        data=doc["data"],
        posterior=posterior or None,
    )


def load_fit(path):
    """Read a fit JSON back into a :class:`FitResult` (model, parameters, covariance).

    The document is validated first (:func:`microfit.io.fit_json.read_fit_document`); a bad
    one raises :class:`~microfit.io.fit_json.FitDocumentError` (a ``ValueError``) naming the
    file and the JSON path.
    """
    from ..io.fit_json import read_fit_document

    return fit_from_dict(read_fit_document(path))
