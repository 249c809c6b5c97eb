"""Paths: where outputs go, Ar resolution of inputs, how a written layer names its source."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import UsdPipelineError

#: Extensions Usd.Stage.Open accepts that wvp reads.
USD_EXTENSIONS = (".usd", ".usda", ".usdc", ".usdz")


def override_path_for(out_path: str | os.PathLike) -> Path:
    """``shot.usda`` -> ``shot.wvp.usdc`` beside it: the sparse layer the root file sublayers."""
    out = Path(out_path)
    return out.with_name(out.stem + ".wvp.usdc")


def _ar_resolves(identifier: str) -> bool:
    """True when the asset resolver finds ``identifier`` (search paths, package-relative paths, URIs)."""
    from pxr import Ar

    try:
        return bool(str(Ar.GetResolver().Resolve(identifier)))
    except RuntimeError:  # Tf.ErrorException from a resolver plugin
        return False


def _ar_extension(identifier: str) -> str:
    """The file format extension of an asset path (of the packaged member for ``a.usdz[b.usdc]``)."""
    from pxr import Ar

    return str(Ar.GetResolver().GetExtension(identifier))


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents (as ``wvp demo`` does); returns those created, outermost
    first. Raises UsdPipelineError when it cannot."""
    missing = []
    probe = folder.absolute()
    while not probe.exists():
        missing.append(probe)
        probe = probe.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsdPipelineError(f"{folder}: cannot create the output folder: {exc.strerror}") from None
    return list(reversed(missing))


def source_asset_path(given: str, relative_to, *, mode: str = "as-given") -> str:
    """The asset path that names the input ``given`` (as the user typed it) in a layer saved in the folder
    ``relative_to``, per ``mode`` (``SOURCE_PATH_MODES``). Paths are joined lexically, never through
    ``realpath``: a folder reached through a link is written as the link, so the output keeps working where
    the show is mounted elsewhere. A package-relative identifier (``a.usdz[b.usdc]``) has its package path
    rewritten so; any other identifier that is not a file path (a URI, a search-path identifier Ar
    resolves) is written unchanged."""
    from pxr import Ar

    given = str(given)
    if Ar.IsPackageRelativePath(given):
        outer, inner = Ar.SplitPackageRelativePathOuter(given)
        return Ar.JoinPackageRelativePath(source_asset_path(outer, relative_to, mode=mode), inner)
    if not os.path.isfile(given):
        return given
    if mode == "as-given" and os.path.isabs(given):
        return given.replace(os.sep, "/")
    absolute = os.path.abspath(given)
    if mode == "absolute":
        return absolute.replace(os.sep, "/")
    try:
        rel = os.path.relpath(absolute, os.path.abspath(relative_to))
    except ValueError:  # another drive on Windows
        return absolute.replace(os.sep, "/")
    rel = rel.replace(os.sep, "/")
    return rel if rel.startswith("../") else "./" + rel


def qc_path_for(out_path) -> Path:
    """``shot.usda`` -> ``shot.wvp.qc.usdc`` beside it: the QC layer the root file sublayers first."""
    out = Path(out_path)
    return out.with_name(out.stem + ".wvp.qc.usdc")
