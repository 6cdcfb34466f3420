"""From a fit to a renderer: glTF 2.0, OpenPBR (MaterialX), Mitsuba 3, Blender.

``microfit.export(fit, to=...)`` converts a fit's parameters to a target's material, writes it
(with the atomic writer, never over an existing file unless ``force``), writes the standard
error of every exported value (delta method, :mod:`.uncertainty`) to ``OUT.uncertainty.json``
and states the fidelity: the target's own BRDF (:mod:`.fidelity`) evaluated on the fitted
table's directions against the fit and the data. ``refit=DATA`` fits the target's model
itself, so that the renderer gets the best it can show.

Nothing heavy is imported here: MaterialX, mitsuba and pygltflib are imported by the target
modules only when they write or read.

The package is callable: ``microfit.export(fit, to=...)`` is :func:`export`, and
``microfit.export`` is this package however it is reached (``import microfit.export as m``,
``from microfit import export``), so ``microfit.export.gltf`` and the other targets are its
modules ([house] issue 23: a function of the package's name used to shadow the package).
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import types
from pathlib import Path
from typing import NamedTuple

from .base import UnsupportedExport
from ..choices import EXPORT_TARGETS

__all__ = ["TARGETS", "UnsupportedExport", "ExportResult", "export", "export_files",
           "target_module"]

#: Target name -> module (``microfit.export.<module>``).
TARGETS = {name: name for name in EXPORT_TARGETS}

#: Conventions written into every sidecar, so a reader never has to guess.
CONVENTIONS = {
    "roughness": "alpha (GGX/Beckmann width); perceptual r with alpha = r^2 where a target says "
                 "'roughness'",
    "alpha_x": "along the tangent turned by 'rotation'",
    "rotation": "radians, counter-clockwise from the tangent towards the bitangent (n x t)",
    "colour": "linear Rec.709 RGB, never sRGB-encoded",
    "brdf": "1/sr, not multiplied by cos(theta)",
}


class ExportResult(NamedTuple):
    """What :func:`export` wrote and how faithful it is.

    Attributes
    ----------
    target : str
    files : list of pathlib.Path
        The material (and what it needs), then the uncertainty sidecar.
    values, stderr : dict
        Exported values and their delta-method standard errors.
    fidelity : Fidelity
        The exported material's BRDF against the fit (and data).
    refit : dict or None
        With ``refit``: the refitted target parameters and the fidelity of the direct
        conversion beside the refit's.
    warnings : tuple of str
        One line each, e.g. a ``refit`` that did not converge (exported all the same: its
        last iterate, with the fidelity it has; the CLI prints them on stderr).
    """

    target: str
    files: list
    values: dict
    stderr: dict
    fidelity: object
    refit: dict | None
    warnings: tuple = ()

    def summary(self):
        lines = [f"{self.target}: wrote " + ", ".join(str(p) for p in self.files)]
        if self.refit is not None:
            direct = self.refit["direct"]
            lines.append("direct conversion " + (direct if isinstance(direct, str)
                                                 else direct.line()))
            lines.append("refit " + self.fidelity.line())
        else:
            lines.append(self.fidelity.line())
        lines += [f"caveat: {c}" for c in self.fidelity.caveats]
        return "\n".join(lines)


def target_module(to):
    """The module of target ``to`` (imported on first use)."""
    if to not in TARGETS:
        raise ValueError(f"unknown export target {to!r}; valid: {', '.join(map(repr, TARGETS))}")
    return importlib.import_module(f"{__name__}.{TARGETS[to]}")


def sidecar_path(out) -> Path:
    """``OUT.uncertainty.json`` beside the export ``OUT``."""
    out = Path(out)
    return out.with_name(out.name + ".uncertainty.json")


def _default_output(source, module):
    """Beside the fit JSON (``FIT.json`` -> ``FIT.gltf``), not in the current folder."""
    if isinstance(source, (str, os.PathLike)):
        return Path(source).with_name(Path(source).stem + module.SUFFIX)
    return Path("fit" + module.SUFFIX)


def export_files(fit, to, output=None, *, refit=None, force=False, plan=None):
    """Every file :func:`export` reads and writes, checked (:mod:`microfit.io.guard`).

    The material ``output`` (default as in :func:`export`), the target's own sidecars (a
    target module's ``outputs(out, plan)``, e.g. Mitsuba's scene dict and mesh) and
    ``OUT.uncertainty.json``; the inputs are ``fit`` and ``refit`` where they are paths.

    Returns
    -------
    microfit.io.guard.FilePlan

    Raises
    ------
    microfit.io.guard.GuardError
        An input that is not a regular file, an output that exists (without ``force``), is
        special, is an input or another output, or whose folder is missing.
    """
    from ..fitting.result import load_fit
    from ..io import guard

    from ..io.fit_json import read_fit_document

    module = target_module(to)
    inputs = []
    if isinstance(fit, (str, os.PathLike)):
        inputs.append(guard.check_input("", fit, what="a fit JSON"))
        read_fit_document(fit, finite=True)  # a null value would reach the renderer's file
    if isinstance(refit, (str, os.PathLike)):
        inputs.append(guard.check_input("--refit", refit, what="a measurement file"))
    out = Path(output) if output is not None else _default_output(fit, module)
    if plan is None:
        loaded = fit if hasattr(fit, "model") else load_fit(fit)
        plan = module.plan(loaded, refit=refit is not None)
    own = getattr(module, "outputs", lambda out_, plan_: [out_])(out, plan)
    outputs = [guard.check_output("-o" if path == out else "-o (sidecar)", path, force=force)
               for path in own]
    outputs.append(guard.check_output("-o (sidecar)", sidecar_path(out), force=force))
    return guard.check_plan(inputs, outputs)


def export(fit, to, output=None, *, refit=None, force=False, directions=None) -> ExportResult:
    """Export a fit to a renderer's material, with uncertainty and a fidelity statement.

    Parameters
    ----------
    fit : str, os.PathLike or microfit.FitResult
        A ``microfit.fit/1`` JSON file (read with :func:`microfit.load_fit`) or a result.
    to : {"gltf", "openpbr", "mitsuba", "blender"}
    output : path, optional
        Default: the fit's file name with the target's suffix (``.gltf``, ``.mtlx``,
        ``.xml``, ``.py``) in the current folder.
    refit : str, os.PathLike or microfit.MeasurementTable, optional
        Fit the target's own model to these data (``microfit.fit`` with the target's
        options and fixed parts) and export that instead; both fidelities are reported.
    force : bool
        Overwrite existing outputs.
    directions : tuple (wi, wo, values or None), optional
        Where to state the fidelity; default the fitted table (``data.path`` of the fit, if
        its SHA-256 still matches), else a fixed hemisphere grid.

    Returns
    -------
    ExportResult

    Raises
    ------
    UnsupportedExport
        The target cannot represent the fit (e.g. Beckmann to glTF without ``refit``); its
        subclass :class:`~microfit.export.base.ExportValueError` for a fit parameter or an
        exported value that is not finite or outside the target's documented range (the
        module's ``RANGES``), checked before anything is written.
    microfit.io.guard.GuardError
        A path the file policy refuses (:func:`export_files`; a ``ValueError``): checked
        before anything is computed; the outputs are then written as one set.
    """
    from .. import fit as _fit
    from ..data import MeasurementTable
    from ..io import guard
    from ..io.atomic import atomic_write
    from ..fitting.result import load_fit
    from .fidelity import fidelity as _fidelity
    from .fidelity import hemisphere_grid
    from .uncertainty import fit_vector, propagate

    from .base import check_values, param_ranges

    module = target_module(to)
    source = fit
    if not hasattr(fit, "model"):
        fit = load_fit(fit)
    label = str(source) if isinstance(source, (str, os.PathLike)) else "fit"
    names = _names(fit.model)
    check_values(label, {k: v for k, v in fit.params.items() if k in names},
                 param_ranges(names))
    out = Path(output) if output is not None else _default_output(source, module)
    plan = module.plan(fit, refit=refit is not None)
    files = export_files(source, to, out, refit=refit, force=force, plan=plan)
    table = None
    if refit is not None:
        table = refit if hasattr(refit, "wi") else MeasurementTable.read_csv(refit)
    if directions is None:
        directions = _directions(fit, table, source)
    wi, wo, data, where = directions if len(directions) == 4 else (*directions, "given")
    if wi is None:
        wi, wo = hemisphere_grid()
        data, where = None, "hemisphere-grid"

    def converted(result, plan_):
        prop = propagate(lambda p: module.convert(result.model, plan_, p), fit_vector(result))
        tparams = module.target_params(plan_, prop.values)
        return prop, tparams

    refit_info = None
    warnings_ = []
    if table is not None:
        direct = None
        try:
            direct_plan = module.plan(fit)
            _, dparams = converted(fit, direct_plan)
            direct = _fidelity(direct_plan.target, dparams, fit, wi, wo, data, where)
        except UnsupportedExport as err:
            direct = str(err)
        target = plan.target
        refitted = _fit(table, target.model, fix=dict(target.fixed) or None)
        if not refitted.converged:
            message = (refitted.diagnostics or {}).get("message", "")
            warnings_.append(f"the --refit fit of {to}'s model did not converge"
                             + (f" ({message})" if message else "")
                             + "; its last iterate is exported, see the fidelity")
        plan = module.plan(refitted)
        prop, tparams = converted(refitted, plan)
        fid = _fidelity(plan.target, tparams, fit, wi, wo, data, where)
        refit_info = {"direct": direct, "result": refitted}
    else:
        prop, tparams = converted(fit, plan)
        fid = _fidelity(plan.target, tparams, fit, wi, wo, data, where)

    check_values(to, prop.values, getattr(module, "RANGES", {}))
    extras = {"microfit": {"fit": str(source) if refit_info is None else "refit",
                           "fidelity": fid.as_dict()}}
    side = _sidecar(to, fit, prop, fid, refit_info, plan, getattr(module, "RANGES", {}))
    with guard.write_outputs(files):
        written = module.write(out, prop.values, prop.stderr, plan, force=force, extras=extras)
        atomic_write(sidecar_path(out), json.dumps(side, indent=2, allow_nan=False) + "\n",
                     force=force)
    files = list(written) + [sidecar_path(out)]
    refit_out = None
    if refit_info is not None:
        d = refit_info["direct"]
        refit_out = {"direct": d, "params": refit_info["result"].params,
                     "stderr": refit_info["result"].stderr}
        refit_out["converged"] = bool(refit_info["result"].converged)
    return ExportResult(to, files, prop.values, prop.stderr, fid, refit_out, tuple(warnings_))


def _names(model):
    return tuple(model.param_names) + tuple(model.optional_param_names)


def _directions(fit, table, source):
    """``(wi, wo, data, where)`` for the fidelity statement."""
    from ..data import MeasurementTable

    if table is not None:
        return table.wi, table.wo, table.values, "refit-table"
    path = (fit.data or {}).get("path")
    if path:
        candidates = [Path(path)]
        if isinstance(source, (str, os.PathLike)):
            candidates.append(Path(source).parent / path)
        for cand in candidates:
            if not cand.is_file():
                continue
            try:
                t = MeasurementTable.read_csv(cand)
            except (ValueError, OSError):
                continue
            if fit.data.get("sha256") in (None, t.sha256):
                return t.wi, t.wo, t.values, "fitted-table"
    return None, None, None, "hemisphere-grid"


def _sidecar(to, fit, prop, fid, refit_info, plan, ranges):
    values = {k: {"value": prop.values[k], "stderr": prop.stderr[k]} for k in prop.values}
    for k, entry in values.items():
        if k in ranges:  # checked before writing (base.check_values)
            entry["range"] = {"low": ranges[k].low, "high": ranges[k].high,
                              "documented": ranges[k].source}
    doc = {
        "schema": "microfit.export-uncertainty/1",
        "target": to,
        "method": "delta method: covariance J C J^T of the exported values, J the Jacobian of "
                  "the conversion at the fit (jax.jacfwd), C the fit's Laplace covariance",
        "conventions": CONVENTIONS,
        "values": values,
        "choices": plan.choices,
        "target_model": {"model": {k: getattr(plan.target.model, k) for k in (
            "ndf", "anisotropic", "masking", "fresnel", "diffuse", "multiscatter")},
            "diffuse_rule": plan.target.diffuse_rule},
        "fidelity": fid.as_dict(),
        "source_model": {k: getattr(fit.model, k) for k in (
            "ndf", "anisotropic", "masking", "fresnel", "diffuse", "multiscatter")},
    }
    if refit_info is not None:
        direct = refit_info["direct"]
        doc["refit"] = {
            "direct_conversion": direct if isinstance(direct, str) else direct.as_dict(),
            "refit": fid.as_dict(),
            "params": {k: v for k, v in refit_info["result"].params.items()},
            "stderr": {k: v for k, v in refit_info["result"].stderr.items()},
            "converged": bool(refit_info["result"].converged),
        }
    from ..io.fit_json import json_safe

    return json_safe(doc)


class _CallablePackage(types.ModuleType):
    """This package's module type: calling the package calls :func:`export`."""

    def __call__(self, fit, to, output=None, *, refit=None, force=False,
                 directions=None) -> ExportResult:
        """:func:`export` (``microfit.export(fit, to=...)``)."""
        return export(fit, to, output, refit=refit, force=force, directions=directions)


sys.modules[__name__].__class__ = _CallablePackage
