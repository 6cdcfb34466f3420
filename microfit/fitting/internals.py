"""The fitting engine's parts for benchmarks and tests; no stability promise.

What ``benchmarks/`` and ``tests/`` use of the engine's private modules, re-exported by name
so that no file outside :mod:`microfit.fitting` imports them ([house] issue 23). These names
change with the engine, without deprecation; library code uses :mod:`microfit.fitting`'s own
names (``fit``, ``fit_batch``, ``sample_posterior``) instead. Each name is documented where it
is defined (the module named on its line below); importing this module loads nothing that
``import microfit.fitting`` does not.
"""

from ._assess import ILL_CONDITION as ILL_CONDITION  # the verdict of a solve
from ._assess import assess as assess
from ._derived import derived_names as derived_names  # entries derived from a parameter
from ._derived import derived_source as derived_source
from ._derived import derived_values as derived_values
from ._ensemble import Laplace as Laplace  # the emcee ensemble run
from ._ensemble import RunSettings as RunSettings
from ._ensemble import initial_positions as initial_positions
from ._ensemble import reduce_run as reduce_run
from ._ensemble import run_ensemble as run_ensemble
from ._init import GRID_ROWS as GRID_ROWS
from ._init import best_start as best_start  # the grid start
from ._init import best_starts_stacked as best_starts_stacked
from ._init import grid_starts as grid_starts
from ._init import grid_table as grid_table
from ._init import stack_candidates as stack_candidates
from ._layout import Layout as Layout  # the free parameters as one vector
from ._layout import layout_for as layout_for
from ._logprob import BatchedLogProb as BatchedLogProb  # the posterior's log density
from ._logprob import batched as batched
from ._logprob import build_target as build_target
from ._logprob import compile_log_prob as compile_log_prob
from ._problem import BATCH_AXES as BATCH_AXES  # the prepared problem
from ._problem import CHUNK_ROWS as CHUNK_ROWS
from ._problem import COARSE_SIZE as COARSE_SIZE
from ._problem import Chunks as Chunks
from ._problem import MIN_BUCKET as MIN_BUCKET
from ._problem import bucket_size as bucket_size
from ._problem import host_terms as host_terms
from ._problem import prepare as prepare
from ._problem import prepare_chunks as prepare_chunks
from ._problem import prepare_stacked as prepare_stacked
from ._problem import subsample as subsample
from ._residual import columns as columns  # the residual, its Jacobian, the normal terms
from ._residual import jacobian as jacobian
from ._residual import normal_terms as normal_terms
from ._residual import residual as residual
from ._pool import pool_step as pool_step  # the general engine's device pool (optimistix)
from ._solver import SUCCESS as SUCCESS  # the solvers
from ._solver import Limits as Limits
from ._solver import SolveOutput as SolveOutput
from ._solver import chunk_terms_impl as chunk_terms_impl
from ._solver import solve as solve
from ._solver import solve_chunks as solve_chunks
from ._solver import stacked_terms_at as stacked_terms_at
from ._solver.lm import solve_host as solve_host
from ._solver.lm import solve_pool as solve_pool
from ._solver.lm import DAMPING as DAMPING  # the LM solver's initial damping
from ._texel_batch import assess_one as assess_one  # the texel batch engine
from ._texel_batch import assess_stacked as assess_stacked
from ._texel_batch import fit_texel_batch as fit_texel_batch
from ._texel_batch import linearise_stacked as linearise_stacked
from ._texel_batch import stack_tables as stack_tables
from ._texel_batch import unsupported as unsupported

__all__ = [
    "BATCH_AXES", "CHUNK_ROWS", "COARSE_SIZE", "Chunks", "DAMPING", "GRID_ROWS", "ILL_CONDITION",
    "MIN_BUCKET", "chunk_terms_impl", "grid_starts", "grid_table", "stack_candidates",
    "SUCCESS", "BatchedLogProb", "Laplace", "Layout", "Limits", "RunSettings", "SolveOutput",
    "assess", "assess_one", "assess_stacked", "batched", "best_start", "best_starts_stacked",
    "bucket_size", "build_target", "columns", "compile_log_prob", "derived_names",
    "derived_source", "derived_values", "fit_texel_batch", "host_terms", "initial_positions",
    "jacobian", "layout_for", "linearise_stacked", "normal_terms", "pool_step", "prepare",
    "prepare_chunks",
    "prepare_stacked", "reduce_run", "residual", "run_ensemble", "solve", "solve_chunks",
    "solve_host", "solve_pool", "stack_tables", "stacked_terms_at", "subsample", "unsupported",
]
