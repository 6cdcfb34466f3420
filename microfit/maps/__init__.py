"""Per-texel (SVBRDF) fits of image captures: many small problems in lanes, tiles, maps.

* :func:`read_capture` -- a capture (EXR stack + JSON manifest, or NPZ arrays), or a rig's
  (``microfit.capture/2``, :mod:`microfit.maps.rig`);
* :func:`fit_texels` -- the batched solver for many small tables (texels in lanes);
* :func:`fit_maps` -- a whole capture, tiled, checkpointed, sharded; EXR maps + manifest.

``import microfit`` does not import this package (it needs OpenEXR for files).
"""

from ..solve import SolverConfig as SolverConfig
from ..solve import TexelFit as TexelFit
from .texels import fit_texels as fit_texels
from .capture import Capture as Capture
from .capture import CaptureError as CaptureError
from .capture import read_capture as read_capture
from .rig import RigCapture as RigCapture
from .run import fit_maps as fit_maps
from .sharding import texel_sharding as texel_sharding
from .tiles import CheckpointError as CheckpointError

__all__ = ["Capture", "CaptureError", "CheckpointError", "RigCapture", "SolverConfig",
           "TexelFit", "fit_maps", "fit_texels", "read_capture", "texel_sharding"]
