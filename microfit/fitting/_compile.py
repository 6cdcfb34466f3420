"""The executable cache moved to :mod:`microfit.cache`; this name re-exports its public face."""
# transitional: removed at merge (importers switch to ``microfit.cache``)

from ..cache import COMPILE_STATS as COMPILE_STATS  # noqa: F401
from ..cache import call as call  # noqa: F401
from ..cache import compiled as compiled  # noqa: F401
from ..cache import disable_persistent_cache as disable_persistent_cache  # noqa: F401
from ..cache import enable_persistent_cache as enable_persistent_cache  # noqa: F401
from ..cache import persistent_cache_dir as persistent_cache_dir  # noqa: F401
