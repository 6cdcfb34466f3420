"""microfit: fit microfacet BRDF models to measured reflectance, with uncertainty.

``import microfit`` is light: it imports nothing but this file. Every public name below is
loaded on first use (PEP 562), so that the ``microfit`` command answers ``--version``,
``--help`` and usage errors without JAX or numpy, a module of the core --
``microfit.io.atomic``, ``microfit.frames`` (what data_synth uses) -- does not load the
solvers (optimistix, lineax), and emcee, OpenEXR, matplotlib or colour are never imported
by ``import microfit``.
"""

import importlib as _importlib

__version__ = "0.1.0"

#: Every public name, loaded on first use: name -> (module, attribute; None for the module).
_LAZY = {
    "energy": (".energy", None),
    "fresnel": (".fresnel", None),
    "frames": (".frames", None),
    "masking": (".masking", None),
    "ndf": (".ndf", None),
    "roughness": (".roughness", None),
    "sampling": (".sampling", None),
    "MeasurementError": (".data", "MeasurementError"),
    "MeasurementTable": (".data", "MeasurementTable"),
    "export": (".export", None),  # the package, callable as its export(); targets load on use
    "Model": (".model", "Model"),
    "ConvergenceWarning": (".fitting", "ConvergenceWarning"),
    "FitResult": (".fitting", "FitResult"),
    "fit": (".fitting", "fit"),
    "compare": (".comparison", "compare"),
    "fit_batch": (".fitting", "fit_batch"),
    "load_fit": (".fitting.result", "load_fit"),
    "Posterior": (".fitting.posterior", "Posterior"),
    "sample_posterior": (".fitting.posterior", "sample_posterior"),
}


def __getattr__(name):
    if name not in _LAZY:
        raise AttributeError(f"module 'microfit' has no attribute {name!r}")
    module, attribute = _LAZY[name]
    value = _importlib.import_module(module, __name__)
    if attribute is not None:
        value = getattr(value, attribute)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "ConvergenceWarning",
    "FitResult",
    "MeasurementError",
    "MeasurementTable",
    "Model",
    "Posterior",
    "sample_posterior",
    "compare",
    "energy",
    "export",
    "fit",
    "fit_batch",
    "fresnel",
    "frames",
    "load_fit",
    "masking",
    "ndf",
    "roughness",
    "sampling",
    "__version__",
]
