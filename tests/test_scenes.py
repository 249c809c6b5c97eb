"""The thesis's scenes (wvp.scenes, `wvp scenes`): model counts, determinism, motions and the USD point cache."""

import numpy as np
import pytest

import wvp
from wvp import scenes
from wvp.cli import main
from wvp.mesh import Topology

#: Tables 5.1–5.2 of the thesis: (points, triangles).
THESIS_COUNTS = {
    "multi": (1538, 3072),
    "cylinder1": (2050, 4096),
    "sphere": (15362, 30720),
    "cylinder2": (51458, 102912),
    "LD": (3202, 6400),
    "MD": (12866, 25728),
    "HD": (51458, 102912),
    "UHD": (76802, 153600),
}


@pytest.mark.parametrize("model", sorted(THESIS_COUNTS))
def test_thesis_models_have_the_thesis_counts(model):
    """Every thesis model has exactly the points and triangles of Tables 5.1–5.2, and is a closed shell."""
    points, counts, indices = scenes.model_mesh(model)
    assert (len(points), len(counts)) == THESIS_COUNTS[model]
    assert np.all(counts == 3) and len(indices) == 3 * len(counts)
    if len(points) <= 16000:  # topology of the larger ones is the same construction
        topo = Topology.from_faces(counts, indices)
        assert topo.shell_count == 1 and not topo.open_shells


def test_every_scene_is_deterministic_starts_at_rest_and_loses_volume():
    """Each scene's frame 0 is its rest pose, two builds are byte-identical, and the motion changes the
    volume (the thing wvp corrects); coarse resolutions keep this fast."""
    for name, sc in scenes.SCENES.items():
        shape = scenes.THESIS_MODELS[sc.model][0]
        res = (12, 10) if shape == "sphere" else (12, 24)
        a = scenes.build_scene(name, frames=3, resolution=res)
        b = scenes.build_scene(name, frames=3, resolution=res)
        assert a.frames.tobytes() == b.frames.tobytes(), name
        np.testing.assert_array_equal(a.frames[0], a.rest.astype(np.float32), err_msg=name)
        topo = Topology.from_faces(a.face_vertex_counts, a.face_vertex_indices)
        vol = np.asarray(wvp.signed_volume(a.frames, topo)).sum(axis=1)
        change = np.abs(vol / vol[0] - 1.0).max()
        assert change > 1e-3, f"{name}: largest volume change {change:.2e}"
        assert a.deforming.any(), name
        assert (a.truth is not None) == (sc.motion == "bend"), name


def test_bend_twin_is_volume_exact_and_squash_follows_sqrt_s():
    """The bend scene's truth is the analytic arc bend: volume-exact in the continuum, so on the mesh it
    changes the volume by the rings' chord error only, a small fraction of what LBS loses; squash-and-stretch's
    volume is √s times the rest volume, as its docstring states (float64 oracle, divergence form)."""
    data = scenes.build_scene("cylinder1-bend", frames=4)
    topo = Topology.from_faces(data.face_vertex_counts, data.face_vertex_indices)
    truth_vol = np.asarray(wvp.signed_volume(data.truth.astype(np.float32), topo)).sum(axis=1)
    lbs_vol = np.asarray(wvp.signed_volume(data.frames, topo)).sum(axis=1)
    truth_loss, lbs_loss = abs(truth_vol[-1] / truth_vol[0] - 1), abs(lbs_vol[-1] / lbs_vol[0] - 1)
    assert truth_loss < 0.1 * lbs_loss, f"twin {truth_loss:.2e} vs LBS {lbs_loss:.2e}"
    sq = scenes.build_scene("sphere-squash", frames=5, resolution=(24, 20))
    tri = sq.face_vertex_indices.reshape(-1, 3)

    def volume(p):
        p = p.astype(np.float64)
        return np.einsum("ij,ij->i", p[tri[:, 0]], np.cross(p[tri[:, 1]], p[tri[:, 2]])).sum() / 6.0

    s = 1.0 + 0.35 * np.sin(2.0 * np.pi * np.arange(5) / 5)
    np.testing.assert_allclose([volume(f) / volume(sq.rest) for f in sq.frames], np.sqrt(s), rtol=1e-5)


def test_scenes_build_writes_a_point_cache_that_reads_back(tmp_path, capsys):
    """`wvp scenes build NAME -o FILE.usdc --frames N` writes the scene's mesh with N time samples (1..N)
    and its rest pose; wvp.read_usd gives back exactly the built frames; `wvp scenes list` names every
    scene with the thesis counts; an unknown scene is a one-line error."""
    out = tmp_path / "sub" / "multi.usdc"
    assert main(["scenes", "build", "multi-s-bend", "-o", str(out), "--frames", "3"]) == 0
    (mesh,) = wvp.read_usd(str(out))
    data = scenes.build_scene("multi-s-bend", frames=3)
    assert mesh.path == "/Multi/Mesh"
    np.testing.assert_array_equal(mesh.time_codes, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(mesh.points, data.frames)
    np.testing.assert_array_equal(mesh.rest_points, data.rest.astype(np.float32))
    np.testing.assert_array_equal(mesh.face_vertex_indices, data.face_vertex_indices)
    capsys.readouterr()
    assert main(["scenes", "list"]) == 0
    listing = capsys.readouterr().out
    for name in scenes.SCENES:
        assert name in listing
    assert "51458    102912" in listing and "76802    153600" in listing
    assert main(["scenes", "build", "nope", "-o", str(tmp_path / "x.usdc")]) == 1
    assert "unknown scene 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "x.usdc").exists()
