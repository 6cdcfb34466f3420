"""The diagnostics of one fit: :class:`FitDiagnostics`, whose dict form is the ``fit`` block of
the ``microfit.fit/1`` document (:mod:`microfit.io.fit_json`).

One typed field per key a fit writes: :func:`microfit.fit` (:mod:`.lsq`), its assessment
(:mod:`._assess`), :func:`microfit.fit_batch`'s tables (:mod:`.batch`) and ``microfit fit``
(:mod:`microfit.cli.fit`). A field a fit did not write is *absent*: it reads ``None`` as an
attribute and is missing from the dict form, so :meth:`FitDiagnostics.to_dict` gives the same
keys, in the same order, as the free dict it replaces (a ``robust_scale`` of ``None`` is
present: the fit wrote it). Nothing else can be set, so a new key needs a field here.

The attribute form (``result.diagnostics.converged``) is the API. For code written against
the dict, the record is also a mapping of its present fields (``d["converged"]``, ``.get``,
``in``, iteration, ``dict(d)``) that accepts assignment, ``update`` and ``pop`` of its fields
only (an unknown key is a :class:`KeyError`).

The nested blocks stay JSON-shaped dicts: ``identifiability`` and ``lack_of_fit`` are the
verdict's (:func:`._assess.verdict_diagnostics`, :mod:`microfit.solve.lackfit`), ``init`` is
keyed by parameter name, ``starts`` is a list of one dict per start, and ``posterior`` is the
posterior's own diagnostics (:attr:`.posterior_result.Posterior.diagnostics`); the report
(:mod:`.report`) reads them as dicts.
"""

from __future__ import annotations

from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass, field, fields

__all__ = ["FitDiagnostics", "FIELDS"]

#: The default of every field: not written by the fit (stored as ``None``, kept out of the
#: dict form).
_ABSENT = object()


def _absent():
    return field(default=_ABSENT)


@dataclass(eq=False, repr=False)
class FitDiagnostics(MutableMapping):
    """How one fit went, one field per key of the document's ``fit`` block (in its order).

    Construct with keyword arguments (every field optional) or :meth:`from_dict`; read
    with attributes; write the document's block with :meth:`to_dict` (not
    ``dataclasses.asdict``/``replace``, which read an absent field as a present ``None``).
    """

    # -- the fit's configuration (lsq.fit, fit_batch)
    solver: str | None = _absent()
    """The solver (``"lm"``, ``"optimistix-lm"``, ...)."""
    loss: str | None = _absent()
    """The loss (:data:`microfit.fitting.losses.LOSSES`)."""
    dtype: str | None = _absent()
    """``"float64"`` or ``"float32"``."""
    n_free: int | None = _absent()
    """Free entries of the solve (channels counted)."""
    # -- the starts and stages (lsq.fit only)
    grid_minima: int | None = _absent()
    """Distinct local minima of the grid objective (written when the fit picked its starts)."""
    init: dict | None = _absent()
    """The start of the best run: free parameter name -> value (float or list)."""
    starts: list | None = _absent()
    """One dict per start, best first: ``objective``, ``steps``, ``result``, ``abandoned``."""
    refine_s: float | None = _absent()
    """Seconds of the refine on the whole table (written when fitted coarse to fine)."""
    coarse_to_fine: bool | None = _absent()
    """Whether a subsample was fitted first."""
    # -- the verdict (_assess.verdict_diagnostics: every entry point)
    identifiability: dict | None = _absent()
    """``n_residuals``, ``n_effective``, ``n_free``, ``dof``, ``rank``, ``condition``,
    ``undetermined`` of the equilibrated ``J^T J``."""
    lack_of_fit: dict | None = _absent()
    """The lack-of-fit test (``test``, ``statistic``, ``ratio``, ``p_value``, ``flag``), or
    ``None`` when it could not be run."""
    warnings: list | None = _absent()
    """Warnings of a fit that converged (ill-determined, lack of fit, duplicate rows)."""
    at_bound: list | None = _absent()
    """Labels of the entries held on a bound."""
    # -- the outcome
    converged: bool | None = _absent()
    """Whether the fit converged by the assessment's rule (not the solver's own flag)."""
    message: str | None = _absent()
    """Why (``"converged"``, or what failed)."""
    solver_result: int | None = _absent()
    """The solver's result code (0: it claimed success)."""
    steps: int | None = _absent()
    """Solver steps, every start and stage."""
    final_steps: int | None = _absent()
    """Steps of the last solve."""
    objective: float | None = _absent()
    """The objective ``r^T r`` at the solution (scaled residual)."""
    residual_rms: float | None = _absent()
    """``sqrt(objective)``."""
    n_samples: int | None = _absent()
    """Rows of the table."""
    n_channels: int | None = _absent()
    """Channels of the table."""
    gauss_newton_step_in_stderr: float | None = _absent()
    """The largest remaining Gauss-Newton step, in standard errors."""
    covariance: str | None = _absent()
    """``"absolute (sigma given)"`` or ``"scaled by the residual variance"``."""
    robust_scale: float | None = _absent()
    """Cauchy scale ``c`` of the robust loss (``None`` for the other losses)."""
    compile_time_s: float | None = _absent()
    """Of ``wall_time_s``, compiling or loading compiled programs."""
    robust_downweighted: int | None = _absent()
    """Rows the robust loss downweights (written with ``loss="robust"``)."""
    wall_time_s: float | None = _absent()
    """The fit, compiling included."""
    # -- written by `microfit fit` (cli/fit.py)
    posterior: dict | None = _absent()
    """The posterior's diagnostics (``--posterior``)."""
    load_time_s: float | None = _absent()
    """Reading the table."""
    fit_time_s: float | None = _absent()
    """``wall_time_s`` less ``compile_time_s``."""
    compiles: int | None = _absent()
    """Programs compiled by this run (0 when all came from the cache)."""
    executables_loaded: int | None = _absent()
    """Compiled programs loaded from the persistent cache."""
    end_to_end_s: float | None = _absent()
    """From the process start to the document."""
    end_to_end_from: str | None = _absent()
    """What ``end_to_end_s`` is measured from (``"process start"``, ...)."""
    # -- one table of fit_batch
    batch: bool | None = _absent()
    """``True`` for a table fitted by :func:`microfit.fit_batch`."""
    engine: str | None = _absent()
    """The batch engine that fitted the table (``"texels"`` or ``"general"``)."""

    # ------------------------------------------------------------------ presence
    def __setattr__(self, name, value):
        if name not in _NAMES:
            raise AttributeError(f"FitDiagnostics has no field {name!r} (add one in "
                                 "microfit/fitting/diagnostics.py)")
        present = self.__dict__.setdefault("_present", set())
        if value is _ABSENT:
            present.discard(name)
            value = None
        else:
            present.add(name)
        object.__setattr__(self, name, value)

    @classmethod
    def from_dict(cls, block):
        """The record of a ``fit`` block (a dict, e.g. a document read back). Keys this
        version has no field for are kept as they are (read-only, after the fields)."""
        if isinstance(block, FitDiagnostics):
            return block
        known = {k: v for k, v in block.items() if k in _NAMES}
        out = cls(**known)
        extra = {k: v for k, v in block.items() if k not in _NAMES}
        if extra:
            out.__dict__["_extra"] = extra
        return out

    def to_dict(self):
        """The ``fit`` block: the fields the fit wrote, in field order (a new dict; the
        values themselves are not copied)."""
        return dict(self.items())

    # ------------------------------------------------------------------ the mapping form
    def __getitem__(self, key):
        if key in _NAMES:
            if key in self.__dict__.get("_present", ()):
                return self.__dict__[key]
        elif key in self.__dict__.get("_extra", {}):
            return self.__dict__["_extra"][key]
        raise KeyError(key)

    def __iter__(self):
        present = self.__dict__.get("_present", set())
        yield from (name for name in FIELDS if name in present)
        yield from self.__dict__.get("_extra", {})

    def __len__(self):
        return len(self.__dict__.get("_present", ())) + len(self.__dict__.get("_extra", {}))

    def __setitem__(self, key, value):
        if key not in _NAMES:
            raise KeyError(f"{key!r} is not a FitDiagnostics field (add one in "
                           "microfit/fitting/diagnostics.py)")
        setattr(self, key, value)

    def __delitem__(self, key):
        if key not in self:
            raise KeyError(key)
        if key in _NAMES:
            setattr(self, key, _ABSENT)
        else:
            del self.__dict__["_extra"][key]

    def copy(self):
        """A shallow copy (as ``dict.copy``)."""
        return FitDiagnostics.from_dict(dict(self))

    __copy__ = copy

    def __repr__(self):
        return f"FitDiagnostics({', '.join(f'{k}={v!r}' for k, v in self.items())})"


#: The field names, in the order of the document's ``fit`` block.
FIELDS = tuple(f.name for f in fields(FitDiagnostics))
_NAMES = frozenset(FIELDS)


def as_diagnostics(value):
    """``value`` (a :class:`FitDiagnostics`, a dict or ``None``) as a :class:`FitDiagnostics`."""
    return FitDiagnostics() if value is None else FitDiagnostics.from_dict(value)
