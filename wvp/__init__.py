"""wvp: restore lost volume in animated meshes (deformation-based volume preservation).

The public API. Importing wvp touches neither ``pxr`` nor ``pyopencl``: the USD functions load
``wvp.pipeline`` (and usd-core) on first use, the OpenCL backend loads ``pyopencl`` when asked for. Nothing is printed on import or first use (Warp's
banner, module loads and CUDA probe included) unless asked: ``wvp.set_verbose(True)`` or ``WVP_VERBOSE=1``.
"""

from .core.corrector import CorrectionResult, VolumeCorrector
from .core.settings import CorrectionSettings
from .dispatch import correct_points
from .geometry import deformation_gradients, deformation_weights, signed_volume, vertex_normals
from .mesh import Topology
from .runtime import set_verbose
from .tolerances import tol
from .version import __version__ as __version__

_PIPELINE_NAMES = ("read_usd", "correct", "write_usd", "correct_stage", "AnimatedMesh", "Report")

__all__ = [
    "Topology",
    "signed_volume",
    "deformation_gradients",
    "deformation_weights",
    "vertex_normals",
    "correct_points",
    "CorrectionResult",
    "CorrectionSettings",
    "VolumeCorrector",
    "tol",
    "set_verbose",
    *_PIPELINE_NAMES,
]


def __getattr__(name):
    if name in _PIPELINE_NAMES:
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'wvp' has no attribute {name!r}")
