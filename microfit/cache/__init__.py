"""The executable cache: compiled programs kept per configuration, in memory and on disk.

Every jitted program of microfit runs through :func:`call` / :func:`compiled`; compilations
and loads are counted in :data:`COMPILE_STATS` (the one counter). With
:func:`enable_persistent_cache` (the CLI and ``microfit warmup`` call it; library users opt
in) executables are also stored in ``$MICROFIT_CACHE_DIR/executables`` (default
``~/.cache/microfit``) and loaded by later processes.

Trust model (as ssh treats ``~/.ssh``): the cache folder and every entry must be owned by the
current user and not writable by group or others, entries must be regular files reached
without following a link, and each entry carries its full configuration key authenticated
with the folder's secret; anything else is refused with one line on stderr and the program is
compiled in memory instead. Details in :mod:`microfit.cache.store`; the one use of jax's
private modules, gated by jax version, in :mod:`microfit.cache._jax_compat`.

Modules: :mod:`~microfit.cache.programs` (lookup, counter, keys), :mod:`~microfit.cache.store`
(trust, entry format, authentication), :mod:`~microfit.cache.trees` (result trees as JSON).
"""

from .programs import COMPILE_STATS as COMPILE_STATS
from .programs import call as call
from .programs import compiled as compiled
from .programs import compile_notice as compile_notice
from .programs import default_cache_dir as default_cache_dir
from .programs import disable_persistent_cache as disable_persistent_cache
from .programs import enable_persistent_cache as enable_persistent_cache
from .programs import MAX_PROGRAMS as MAX_PROGRAMS
from .programs import ProgramTable as ProgramTable
from .programs import persistent_cache_dir as persistent_cache_dir
from .programs import release_programs as release_programs
from .store import ENTRY_FORMAT as ENTRY_FORMAT
from .store import ENTRY_MAX_BYTES as ENTRY_MAX_BYTES

__all__ = ["COMPILE_STATS", "ENTRY_FORMAT", "ENTRY_MAX_BYTES", "MAX_PROGRAMS", "ProgramTable",
           "call", "compile_notice", "compiled", "default_cache_dir",
           "disable_persistent_cache", "enable_persistent_cache", "persistent_cache_dir",
           "release_programs"]
