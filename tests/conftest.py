"""Shared fixtures: the Warp devices to test on, the real assets in tests/assets, small meshes."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from wvp.runtime import init_warp

init_warp()  # quietly: no banner or CUDA probe noise in test output

# Real assets travel with the tests (licence and credit files beside them, tests/assets/README.md).
REAL = Path(__file__).resolve().parent / "assets"

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    """Every available Warp device: cpu always, cuda:0 when present."""
    return request.param


def real_asset(relative: str) -> Path:
    """Path of a file under tests/assets; a missing asset fails the test (it is part of the clone)."""
    path = REAL / relative
    assert path.is_file(), f"real asset {path} missing from the clone"
    return path


def unit_cube():
    """Unit cube [0,1]³ as 6 quads, counter-clockwise seen from outside: (points, counts, indices)."""
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return pts, np.full(6, 4), np.array(quads).ravel()


def numpy_triangle_volumes(points, tris):
    """float64 oracle: divergence-form volume of each triangle, [F, T]."""
    p = np.asarray(points, np.float64)
    a, b, c = p[:, tris[:, 0]], p[:, tris[:, 1]], p[:, tris[:, 2]]
    return np.einsum("fti,fti->ft", a, np.cross(b, c)) / 6.0


def one_ulp_nudge(frames, seed=0):
    """float32 ``frames`` with about half of their coordinates moved by one float32 ulp, up or down at random
    (a change below the input's resolution, for continuity tests)."""
    rng = np.random.default_rng(seed)
    nudged = frames.copy()
    pick = rng.random(nudged.shape) < 0.5
    nudged[pick] = np.nextafter(nudged[pick], np.where(rng.random(pick.sum()) < 0.5, np.inf, -np.inf).astype(np.float32))
    return nudged
