"""microfit: fit microfacet BRDF models to measured reflectance, with uncertainty.

``import microfit`` stays light: it never imports emcee, OpenEXR, matplotlib or colour.
"""

from . import energy as energy
from . import fresnel as fresnel
from . import frames as frames
from . import masking as masking
from . import ndf as ndf
from . import roughness as roughness
from . import sampling as sampling
from .data import MeasurementError as MeasurementError
from .data import MeasurementTable as MeasurementTable
from .export import export as export  # the function; targets import their tools on use
from .model import Model as Model

__version__ = "0.1.0"

#: The fitting API, imported on first use (PEP 562) so that a module of the core --
#: ``microfit.io.atomic``, ``microfit.frames`` (what data_synth uses) -- does not load the
#: solvers (optimistix, lineax): public name -> (module, attribute).
_LAZY = {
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
    import importlib

    module, attribute = _LAZY[name]
    value = getattr(importlib.import_module(module, __name__), attribute)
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
