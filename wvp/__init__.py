"""wvp: restore lost volume in animated meshes (deformation-based volume preservation).

The public API. Importing wvp touches neither ``pxr`` nor ``pyopencl``: the USD functions load
``wvp.pipeline`` (and usd-core) on first use, the OpenCL backend loads ``pyopencl`` when asked for. Nothing is printed on import or first use (Warp's
banner, module loads and CUDA probe included) unless asked: ``wvp.set_verbose(True)`` or ``WVP_VERBOSE=1``.
"""

from .core.settings import CorrectionSettings
from .runtime import set_verbose
from .tolerances import tol
from .version import __version__ as __version__

_PIPELINE_NAMES = ("read_usd", "correct", "write_usd", "correct_stage", "AnimatedMesh", "Report")
#: Names whose modules import Warp (and NumPy), loaded on first use: ``import wvp`` (and so ``wvp``, the
#: command line, which must install its signal handlers at once) stays light.
_LAZY = {
    "CorrectionResult": "core.corrector",
    "VolumeCorrector": "core.corrector",
    "correct_points": "dispatch",
    "deformation_gradients": "geometry",
    "deformation_weights": "geometry",
    "signed_volume": "geometry",
    "vertex_normals": "geometry",
    "Topology": "mesh",
    **{name: "pipeline" for name in _PIPELINE_NAMES},
}

__all__ = [
    "AnimatedMesh",
    "CorrectionResult",
    "CorrectionSettings",
    "Report",
    "Topology",
    "VolumeCorrector",
    "correct",
    "correct_points",
    "correct_stage",
    "deformation_gradients",
    "deformation_weights",
    "read_usd",
    "set_verbose",
    "signed_volume",
    "tol",
    "vertex_normals",
    "write_usd",
]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'wvp' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
