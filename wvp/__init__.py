"""wvp: restore lost volume in animated meshes (deformation-based volume preservation)."""

__version__ = "0.1.0"
