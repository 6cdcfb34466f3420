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
from .fitting import ConvergenceWarning as ConvergenceWarning
from .fitting import FitResult as FitResult
from .fitting import fit as fit
from .fitting import fit_batch as fit_batch
from .io.fit_json import load_fit as load_fit
from .fitting.posterior import Posterior as Posterior
from .fitting.posterior import sample_posterior as sample_posterior
from .model import Model as Model

__version__ = "0.1.0"

__all__ = [
    "ConvergenceWarning",
    "FitResult",
    "MeasurementError",
    "MeasurementTable",
    "Model",
    "Posterior",
    "sample_posterior",
    "energy",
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
