"""Layer plumbing: remap prim prefixes and merge one layer into another with the Sdf API."""

from __future__ import annotations

from pxr import Sdf  # Tf.ErrorException is a RuntimeError

from .errors import UsdPipelineError


def parse_prefixes(prefixes) -> list[tuple[Sdf.Path, Sdf.Path]]:
    """``["SRC=DST", …]`` or ``[(src, dst), …]`` -> absolute prim path pairs; UsdPipelineError otherwise."""
    pairs = []
    for item in prefixes or ():
        src, sep, dst = item.partition("=") if isinstance(item, str) else (item[0], "=", item[1])
        ok = sep and all(Sdf.Path.IsValidPathString(str(p)) for p in (src, dst))
        if not ok or not all(Sdf.Path(str(p)).IsAbsolutePath() and Sdf.Path(str(p)).IsPrimPath()
                             for p in (src, dst)):
            raise UsdPipelineError(f"--prefix {item!r}: expected SRC=DST, two absolute prim paths")
        src, dst = Sdf.Path(str(src)), Sdf.Path(str(dst))
        if dst.HasPrefix(src) or src.HasPrefix(dst):
            raise UsdPipelineError(f"--prefix {src}={dst}: one path lies inside the other")
        pairs.append((src, dst))
    return pairs


def remap_prefixes(layer: Sdf.Layer, prefixes) -> None:
    """Move the specs of ``layer`` under each SRC to DST (``Sdf.Path.ReplacePrefix`` of every path, by a
    namespace edit), DST's missing ancestors becoming ``over``s and SRC's emptied ones removed, so the
    override can be sublayered into a shot that holds the asset under another prim."""
    for src, dst in parse_prefixes(prefixes):
        if layer.GetPrimAtPath(src) is None:
            raise UsdPipelineError(f"--prefix {src}={dst}: the override has no prim at {src}")
        if layer.GetPrimAtPath(dst) is not None:
            raise UsdPipelineError(f"--prefix {src}={dst}: the override already has a prim at {dst}")
        if dst.GetParentPath() != Sdf.Path.absoluteRootPath:
            Sdf.CreatePrimInLayer(layer, dst.GetParentPath())
        edit = Sdf.BatchNamespaceEdit()
        edit.Add(Sdf.NamespaceEdit(src, dst))
        if not layer.Apply(edit):
            raise UsdPipelineError(f"--prefix {src}={dst}: cannot move {src} to {dst} in the override")
        parent = src.GetParentPath()
        while parent != Sdf.Path.absoluteRootPath:
            spec = layer.GetPrimAtPath(parent)
            if spec is None or spec.nameChildren or spec.properties or spec.typeName:
                break
            removal = Sdf.BatchNamespaceEdit()
            removal.Add(Sdf.NamespaceEdit.Remove(parent))
            layer.Apply(removal)
            parent = parent.GetParentPath()
        if layer.defaultPrim and Sdf.Path("/" + layer.defaultPrim) == src:
            layer.defaultPrim = dst.GetPrefixes()[0].name


def merge_layer(source: Sdf.Layer, target: Sdf.Layer) -> None:
    """Author every opinion of ``source`` into ``target`` in one change block: missing prims as ``over``
    (a typeName ``source`` sets is set), missing attributes and relationships copied whole, existing
    attributes get ``source``'s metadata, default and time samples (a sample at the same time code is
    replaced, others are kept: a per-frame loop accumulates its frames)."""
    paths: list = []
    source.Traverse(Sdf.Path.absoluteRootPath, paths.append)
    with Sdf.ChangeBlock():
        for path in sorted(paths, key=lambda p: p.pathElementCount):
            spec = source.GetObjectAtPath(path)
            if isinstance(spec, Sdf.PrimSpec):
                dst = Sdf.CreatePrimInLayer(target, path)
                if spec.typeName:
                    dst.typeName = spec.typeName
            elif isinstance(spec, (Sdf.AttributeSpec, Sdf.RelationshipSpec)):
                existing = target.GetObjectAtPath(path)
                if existing is None or isinstance(spec, Sdf.RelationshipSpec):
                    if not Sdf.CopySpec(source, path, target, path):
                        raise UsdPipelineError(f"{target.identifier}: cannot author {path}")
                    continue
                for key in spec.ListInfoKeys():
                    if key not in ("timeSamples", "default", "typeName", "variability", "custom"):
                        existing.SetInfo(key, spec.GetInfo(key))
                if spec.HasDefaultValue():
                    existing.default = spec.default
                for t in source.ListTimeSamplesForPath(path):
                    target.SetTimeSample(path, t, source.QueryTimeSample(path, t))
