"""The EXR functions moved to :mod:`microfit.io.exr` (the one EXR module); re-exported here."""
# transitional: removed at merge (importers switch to ``microfit.io.exr``)

from ..io.exr import ExrError as ExrError  # noqa: F401
from ..io.exr import exr_info as exr_info  # noqa: F401
from ..io.exr import read_exr_rows as read_exr_rows  # noqa: F401
from ..io.exr import write_exr as write_exr  # noqa: F401
from ..io.exr import write_exr_bands as write_exr_bands  # noqa: F401
