"""Fitting: least squares, posteriors (emcee), batches of fits (``microfit.fitting``)."""

from ..cache import disable_persistent_cache as disable_persistent_cache
from ..cache import enable_persistent_cache as enable_persistent_cache
from ..cache import persistent_cache_dir as persistent_cache_dir
from ._family import shared_programs as shared_programs  # compare: variants share programs
from ._problem import CHUNK_ROWS as CHUNK_ROWS  # the rows of one program call (fit)
from ._problem import bucket_size as bucket_size  # the row counts batch programs are compiled for
from .batch import BatchFitResult as BatchFitResult
from .batch import fit_batch as fit_batch
from .lsq import SOLVERS as SOLVERS
from .lsq import ConvergenceWarning as ConvergenceWarning
from .lsq import fit as fit
from .losses import LOSSES as LOSSES
from .posterior import Posterior as Posterior
from .posterior import sample_posterior as sample_posterior
from .result import FitResult as FitResult
from .result import load_fit as load_fit
