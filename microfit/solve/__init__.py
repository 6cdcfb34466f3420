"""The solver core below :mod:`microfit.fitting` and :mod:`microfit.maps`.

One home for the rules every entry point shares: the numbers (:mod:`.constants`: the log
floor, the start grids, the alpha floor of the lane engine, the rotation wrap, the result
codes), the verdict on a solution (:mod:`.verdict`: converged, identified, rank, condition,
effective degrees of freedom, covariance, the delta method; batched over a leading axis) and
the lack-of-fit test (:mod:`.lackfit`; batched over tables or texels, :mod:`.lackfit_batch`);
the lane engine for many small tables (:mod:`.lanes`: its step loop; :mod:`.lane_records`,
:mod:`.lane_model`, :mod:`.lane_start`, :mod:`.lane_verdict`; its algebra :mod:`.arrow`, its
runner :func:`run_lanes`); the record of many fits at once (:mod:`.stacked`). ``fitting``
and ``maps`` import this package; it imports neither.
"""

from . import constants as constants
from . import lackfit as lackfit
from . import lackfit_batch as lackfit_batch
from . import verdict as verdict
from .constants import LOG_FLOOR as LOG_FLOOR
from .constants import floor_eps as floor_eps
from .constants import wrap_rotation as wrap_rotation
from .lane_records import SolverConfig as SolverConfig
from .lane_records import TexelFit as TexelFit
from .stacked import StackedFit as StackedFit
from .texels import run_lanes as run_lanes
from .verdict import Verdict as Verdict
from .verdict import delta_covariance as delta_covariance
from .verdict import judge as judge

__all__ = ["constants", "lackfit", "lackfit_batch", "verdict", "LOG_FLOOR", "floor_eps",
           "wrap_rotation", "Verdict", "delta_covariance", "judge", "SolverConfig", "TexelFit",
           "StackedFit",
           "run_lanes"]
