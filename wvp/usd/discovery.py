"""Mesh discovery on an open stage: the mask, skinning baked in the session layer, the animated meshes."""

from __future__ import annotations

from pxr import Gf, Pcp, Sdf, Usd, UsdGeom, UsdSkel  # Tf.ErrorException is a RuntimeError

from .errors import UsdPipelineError, tf_message


class _MeshDiscovery:
    """The mesh-finding half of :class:`wvp.usd.reader.StageReader` (its ``__init__`` calls these)."""

    # ---- discovery -------------------------------------------------------------------------------
    def _parse_mask(self, mask, *, flag="--mask"):
        """Prim paths of ``mask`` (list or comma-separated string): any prim; a Mesh is taken itself, any
        other prim stands for the animated meshes beneath it (as usdview's population mask)."""
        if mask is None:
            return None
        if isinstance(mask, str):
            mask = [m for m in mask.split(",")]
        paths = []
        for text in mask:
            text = str(text).strip()
            if not text:
                continue
            if not Sdf.Path.IsValidPathString(text) or not Sdf.Path(text).IsAbsolutePath():
                raise UsdPipelineError(f"{self.path}: {flag} entry {text!r} is not an absolute prim path")
            prim = self.stage.GetPrimAtPath(text)
            if not prim:
                raise UsdPipelineError(f"{self.path}: prim {text} not found")
            if prim.IsInstanceProxy():
                raise UsdPipelineError(
                    f"{self.path}: prim {text} is an instance proxy; wvp cannot author overrides inside "
                    "an instance (mask the prototype's source or de-instance it)"
                )
            paths.append(prim.GetPath())
        if not paths:
            raise UsdPipelineError(f"{self.path}: {flag} is empty")
        return paths

    def _bake(self, mask_paths):
        """Bake skinning of the SkelRoots that hold the meshes to process into the session layer."""
        roots = []
        if mask_paths is None:
            roots = [UsdSkel.Root(p) for p in self.stage.Traverse() if p.IsA(UsdSkel.Root)]
        else:
            seen = set()
            for path in mask_paths:
                prim = self.stage.GetPrimAtPath(path)
                # the SkelRoot above the masked prim, and those beneath it
                found = [UsdSkel.Root.Find(prim)] + [
                    UsdSkel.Root(p) for p in Usd.PrimRange(prim) if p.IsA(UsdSkel.Root)
                ]
                for root in found:
                    if root and root.GetPath() not in seen:
                        seen.add(root.GetPath())
                        roots.append(root)
        # A nested SkelRoot is baked with its outermost ancestor. Record the roots before baking: the bake
        # turns them into Xforms on the session layer.
        roots = [r for r in roots if not UsdSkel.Root.Find(r.GetPrim().GetParent())]
        root_paths = [r.GetPath() for r in roots]
        interval = Gf.Interval.GetFullInterval()
        self._skinned: dict[Sdf.Path, Sdf.Path | None] = {}
        for root in roots:
            try:
                ok = UsdSkel.BakeSkinning(root, interval)
            except RuntimeError as exc:
                raise UsdPipelineError(
                    f"{self.path}: skinning of {root.GetPath()} failed: {tf_message(exc)}"
                ) from None
            if not ok:
                raise UsdPipelineError(f"{self.path}: skinning of {root.GetPath()} failed")
        # Skinned meshes are those whose points the bake authored.
        for mesh_path in self._session_mesh_paths():
            owner = None
            for root_path in root_paths:
                if mesh_path.HasPrefix(root_path):
                    owner = root_path
            self._skinned[mesh_path] = owner

    def _session_mesh_paths(self):
        found = []

        def visit(path):
            if path.IsPropertyPath() and path.name == "points" and self.session.ListTimeSamplesForPath(path):
                found.append(path.GetPrimPath())

        self.session.Traverse(Sdf.Path.absoluteRootPath, visit)
        return found

    def _find_meshes(self, mask_paths) -> list:
        explicit: set = set()
        if mask_paths is None:
            prims = self._animated_meshes(self.stage.Traverse())
            prims += self._note_instanced_meshes({p.GetPath() for p in prims})
        else:
            prims = []
            for path in mask_paths:
                prim = self.stage.GetPrimAtPath(path)
                if prim.IsA(UsdGeom.Mesh):
                    explicit.add(prim.GetPath())
                    beneath = [prim]
                else:
                    beneath = self._animated_meshes(Usd.PrimRange(prim))
                    if not beneath:
                        raise UsdPipelineError(
                            f"{self.path}: prim {path} ({prim.GetTypeName() or 'typeless prim'}) has no "
                            "animated mesh beneath it"
                        )
                prims.extend(p for p in beneath if p not in prims)
        prims = [p for p in prims if not any(p.GetPath().HasPrefix(e) for e in self.exclude)]
        if mask_paths is not None and not prims:
            raise UsdPipelineError(f"{self.path}: --exclude leaves no mesh of --mask to correct")
        spans = [UsdGeom.Mesh(p).GetPointsAttr().GetTimeSamples() for p in prims]
        spans = [(t[0], t[-1]) for t in spans if t]
        #: first and last authored sample over every mesh found: a FrameSpec must lie within it
        self._authored_span = (min(a for a, _ in spans), max(b for _, b in spans)) if spans else None
        meshes = [self._describe(prim, explicit=prim.GetPath() in explicit) for prim in prims]
        meshes = [m for m in meshes if m is not None]
        if self.frames is not None and prims and not meshes:
            raise UsdPipelineError(
                f"{self.path}: frames {','.join(r.text() for r in self.frames)} select no authored time "
                "samples in the frame range of any mesh"
            )
        return meshes

    def _note_instanced_meshes(self, found) -> list:
        """Animated meshes inside instances cannot be overridden through the instance: an instance's
        prototype is composed from its source alone. A source on this stage's own layer stack (an
        internal reference, inherit or specialize) is corrected there, where the override layer reaches
        it, and every instance follows; any other is listed in ``skipped`` with the reason. Returns the
        source prims to correct that ``found`` (prim paths) does not hold yet."""
        sources = []
        for prim in self.stage.Traverse(Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
            if not prim.IsInstanceProxy() or not prim.IsA(UsdGeom.Mesh):
                continue
            if UsdGeom.Mesh(prim).GetPointsAttr().GetNumTimeSamples() == 0:
                continue
            instance = prim.GetParent()
            while instance and not instance.IsInstance():
                instance = instance.GetParent()
            relative = prim.GetPath().MakeRelativePath(instance.GetPath())
            source = None
            root_stack = self.stage.GetPseudoRoot().GetPrimIndex().rootNode.layerStack
            for arc in Usd.PrimCompositionQuery(instance).GetCompositionArcs():
                node = arc.GetTargetNode()
                if arc.GetArcType() == Pcp.ArcTypeRoot or node.layerStack != root_stack:
                    continue
                candidate = self.stage.GetPrimAtPath(node.path.AppendPath(relative))
                if candidate and candidate.IsA(UsdGeom.Mesh) and not candidate.IsInstanceProxy():
                    source = candidate
                    break
            if source is not None:  # on this stage's layer stack (a class, too): the override reaches it
                if source.GetPath() not in found:
                    found.add(source.GetPath())
                    sources.append(source)
                self.warnings.append(
                    f"{prim.GetPath()}: inside instance {instance.GetPath()}; corrected through its "
                    f"source {source.GetPath()}, which every instance shares"
                )
                continue
            self.skipped.append((
                str(prim.GetPath()),
                (f"inside instance {instance.GetPath()}, whose prototype comes from another file; an "
                 "override cannot reach into an instance (set instanceable = false on it, or correct the "
                 "referenced asset)"),
            ))
        return sources

    def _animated_meshes(self, prims) -> list:
        """The meshes of ``prims`` whose points are time-sampled or skinned (a bound mesh without a
        SkelRoot is a warning)."""
        found = []
        for prim in prims:
            if not prim.IsA(UsdGeom.Mesh):
                continue
            points = UsdGeom.Mesh(prim).GetPointsAttr()
            if prim.GetPath() in self._skinned or points.GetNumTimeSamples() > 0:
                found.append(prim)
            elif (
                prim.HasAPI(UsdSkel.BindingAPI)
                and UsdSkel.BindingAPI(prim).GetSkeletonRel().HasAuthoredTargets()
            ):
                self.warnings.append(f"{prim.GetPath()}: bound to a skeleton but not skinned (no SkelRoot?)")
        return found
