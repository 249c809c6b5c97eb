"""wvp.normals: authored face-corner normals carried by their face's rotation keep hard edges."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import unit_cube
from usd_helpers import real

from wvp.normals import carry_corner_normals

#: Degrees two float32 unit normals may differ by from rounding alone (arccos near 1 resolves ~0.01°).
FLOAT32_DEGREES = 0.05


def _rotation(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return z @ y @ x


def _faces(counts, indices):
    start = np.cumsum(counts) - counts
    return [np.asarray(indices[s : s + c]) for s, c in zip(start, counts)]


def _face_normals(points, counts, indices):
    """float64 oracle: unit Newell normal of every polygon, [faces, 3]."""
    out = np.array([np.sum(np.cross(points[f], np.roll(points[f], -1, axis=0)), axis=0)
                    for f in _faces(counts, indices)])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _oracle(rest, frame, counts, indices, rest_normals):
    """float64 oracle, face by face: F = A' Aᵀ (A Aᵀ)⁻¹ with A = [corner offsets | unit normal] of the rest
    pose and A' the frame's, R = polar(F) by SVD, n_c' = R n_c / |R n_c|."""
    rest_fn, frame_fn = _face_normals(rest, counts, indices), _face_normals(frame, counts, indices)
    out, corner = [], 0
    for f, face in enumerate(_faces(counts, indices)):
        a = np.c_[(rest[face] - rest[face].mean(0)).T, rest_fn[f]]
        b = np.c_[(frame[face] - frame[face].mean(0)).T, frame_fn[f]]
        deformation = b @ a.T @ np.linalg.inv(a @ a.T)
        u, _, vt = np.linalg.svd(deformation)
        r = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        for _ in face:
            n = r @ rest_normals[corner]
            out.append(n / np.linalg.norm(n))
            corner += 1
    return np.array(out)


def _angles(a, b):
    """Degrees between rows of a and b."""
    cos = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _tilted_corner_normals(points, counts, indices):
    """Corner normals 16.7° off their face normals, in a different direction per corner."""
    fn = _face_normals(points, counts, indices)[np.repeat(np.arange(len(counts)), counts)]
    return fn + 0.3 * np.roll(fn, 1, axis=1)


def test_kernel_matches_the_polar_decomposition_oracle():
    """On a cube under rigid motion, axis stretch, shear and a general affine map (faces stay planar) the
    Warp kernel's normals equal the float64 SVD polar-decomposition oracle, for corner normals on and off
    their face normals; the rest pose gives the authored normals back."""
    pts, counts, idx = unit_cube()
    rng = np.random.default_rng(7)
    maps = [(_rotation(0.3, -0.7, 1.1), [1, 2, 3]), (np.diag([2.0, 0.5, 1.3]), [0, 0, 0]),
            (np.array([[1, 0.5, 0.2], [0, 1, 0.3], [0, 0, 1]]), [0, 0, 0]),
            (np.eye(3) + 0.4 * rng.standard_normal((3, 3)), [0.5, 0, 0])]
    frames = np.stack([pts] + [pts @ m.T + np.asarray(s) for m, s in maps])
    for rest_normals in (_face_normals(pts, counts, idx)[np.repeat(np.arange(6), 4)],
                         _tilted_corner_normals(pts, counts, idx)):
        got = carry_corner_normals(pts, frames, counts, idx, rest_normals)
        unit = rest_normals / np.linalg.norm(rest_normals, axis=1, keepdims=True)
        assert _angles(got[0], unit).max() < FLOAT32_DEGREES
        for frame, normals in zip(frames[1:], got[1:]):
            assert _angles(normals, _oracle(pts, frame, counts, idx, rest_normals)).max() < FLOAT32_DEGREES


def test_face_normal_maps_onto_the_deformed_face_normal():
    """Under a twist that bends the cube's side quads out of plane each face's own normal is carried onto
    the deformed face's Newell normal, and a corner normal off its face normal keeps its angle to it."""
    pts, counts, idx = unit_cube()
    twisted = pts.copy()
    twisted[4:] = (pts[4:] - 0.5) @ _rotation(0, 0, 0.6).T + 0.5
    rest_fn = _face_normals(pts, counts, idx)
    corner_face = np.repeat(np.arange(6), 4)
    fn = _face_normals(twisted, counts, idx)
    carried = carry_corner_normals(pts, twisted, counts, idx, rest_fn[corner_face])
    assert _angles(carried, fn[corner_face]).max() < FLOAT32_DEGREES
    tilted = _tilted_corner_normals(pts, counts, idx)
    off = carry_corner_normals(pts, twisted, counts, idx, tilted)
    np.testing.assert_allclose(_angles(off, fn[corner_face]), _angles(tilted, rest_fn[corner_face]),
                               atol=FLOAT32_DEGREES)


def test_degenerate_face_keeps_its_rest_normals():
    """A face collapsed to a point in the frame keeps its rest corner normals; the others still rotate."""
    pts, counts, idx = unit_cube()
    frame = pts.copy()
    frame[[0, 1, 2, 3]] = pts[[0, 1, 2, 3]].mean(0)  # the bottom face collapses
    rest_normals = _face_normals(pts, counts, idx)[np.repeat(np.arange(6), 4)]
    got = carry_corner_normals(pts, frame, counts, idx, rest_normals)
    np.testing.assert_allclose(got[:4], rest_normals[:4], atol=1e-6)
    assert np.isfinite(got).all()


def _hard_cube_cache(path, *, indexed=False):
    """A unit cube point cache with faceVarying normals equal to its face normals (``indexed``: as
    ``primvars:normals``, six values and per-corner indices); frame 1 is the rest pose, then the top is
    squashed and twisted (the cube loses volume, its side quads turn non-planar)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    pts, counts, idx = unit_cube()
    frames = []
    for k in range(5):
        f = pts.copy()
        f[4:, 2] = 1.0 - 0.1 * k
        f[4:] = np.c_[(f[4:, :2] - 0.5) @ _rotation(0, 0, 0.15 * k)[:2, :2].T + 0.5, f[4:, 2]]
        frames.append(f)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(stage.DefinePrim("/Root", "Xform"))
    mesh = UsdGeom.Mesh.Define(stage, "/Root/Cube")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(idx, np.int32)))
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))  # the rest pose
    for k, f in enumerate(frames):
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(f.astype(np.float32)), float(k + 1))
    normals = _face_normals(pts, counts, idx)[np.repeat(np.arange(6), 4)]
    if indexed:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                     UsdGeom.Tokens.faceVarying)
        pv.Set(Vt.Vec3fArray.FromNumpy(_face_normals(pts, counts, idx).astype(np.float32)))
        pv.SetIndices(Vt.IntArray.FromNumpy(np.repeat(np.arange(6), 4).astype(np.int32)))
    else:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(5)
    stage.GetRootLayer().Save()
    return normals


@pytest.mark.parametrize("case", ["cube", "indexed-cube", "bake_lbs"])
def test_corrected_stage_keeps_authored_hard_edges(tmp_path, case):
    """`correct_stage` on a hard-edged cube cache and on OpenUSD's bake_lbs MeshWithFaceVaryingNormals: at
    the rest frame the output normals are the authored ones (< 1°), and through the animation every corner
    normal stays within 2° of its corrected face's normal (the smooth recompute was 54.7° / 46° off)."""
    from pxr import Usd, UsdGeom

    from wvp import pipeline, usd

    if case.endswith("cube"):
        path, mesh_path = tmp_path / "cube.usda", "/Root/Cube"
        authored = _hard_cube_cache(path, indexed=case == "indexed-cube")
    else:
        path, mesh_path = real("openusd/bake_lbs.usda"), "/Root/MeshWithFaceVaryingNormals"
        authored = None
    out = tmp_path / "o.usda"
    report = pipeline.correct_stage(path, out, device="cpu", mask=mesh_path)
    assert report.meshes[0].status == "corrected" and report.meshes[0].max_relative_error("before") > 1e-3
    src = usd.StageReader(path, mask=mesh_path).meshes[0]
    authored = src.rest_normals if authored is None else authored
    corner_face = np.repeat(np.arange(len(src.face_vertex_counts)), src.face_vertex_counts)
    stage = Usd.Stage.Open(str(out))
    prim = stage.GetPrimAtPath(mesh_path)
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
    attr = primvar.GetAttr() if case == "indexed-cube" else prim.GetAttribute("normals")
    assert attr.GetMetadata("interpolation") == "faceVarying"
    assert src.rest_normals is not None and len(src.rest_normals) == len(src.face_vertex_indices)
    worst, rest_frames = 0.0, 0
    for t in src.time_codes:
        points = np.asarray(prim.GetAttribute("points").Get(t), np.float64)
        normals = np.asarray(primvar.ComputeFlattened(t) if case == "indexed-cube" else attr.Get(t), np.float64)
        fn = _face_normals(points, src.face_vertex_counts, src.face_vertex_indices)
        worst = max(worst, float(_angles(normals, fn[corner_face]).max()))
        if np.abs(points - src.rest_points).max() < 1e-6:  # the rest frame
            assert _angles(normals, authored).max() < 1.0
            rest_frames += 1
    assert rest_frames >= 1, "no rest frame in the animation: the rest check did not run"
    assert worst < 2.0, f"{case}: a corner normal is {worst:.2f}° off its face"
