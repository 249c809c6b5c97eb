"""The wheel built from the repo ships kernels_cl as package data and the OpenCL backend finds it there.

Builds the wheel from a copy of the sources (the checkout stays clean), installs it with ``--no-deps`` into a
fresh virtual environment, and runs the backend from that environment (numpy, pyopencl, warp, ... come from
the test's own environment, appended to ``sys.path`` after the fresh one so ``wvp`` resolves to the wheel).
Offline when setuptools and wheel are installed (``pip wheel --no-build-isolation``), else through
``python -m build`` (the dev extra), which fetches the build requirements from the package index.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("pyproject.toml", "README.md", "LICENSE", "wvp", "kernels_cl", "scenes")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the repo's sources."""
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        elif path.is_file():
            shutil.copy2(path, src / name)
    dist = tmp_path_factory.mktemp("dist")
    if importlib.util.find_spec("setuptools") and importlib.util.find_spec("wheel"):
        # offline: the installed setuptools + wheel (pyproject's build-system)
        cmd = [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(dist),
        ]
        cmd.append(str(src))
    elif importlib.util.find_spec("build"):
        # the dev extra's `build`: an isolated build environment from the package index
        cmd = [sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(src)]
    else:
        pytest.skip("building the wheel needs setuptools + wheel, or build (pip install build)")
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
    assert proc.returncode == 0, f"wheel build failed:\n{proc.stdout}\n{proc.stderr}"
    (found,) = dist.glob("wvp-*.whl")
    return found


def test_dev_extra_holds_the_build_requirements():
    """Every `[build-system] requires` package is in the `dev` extra, so `pip install -e ".[dev]"` gives the
    offline build above what it needs (a Python >= 3.12 venv has no setuptools of its own)."""
    tomllib = pytest.importorskip("tomllib", reason="tomllib needs Python >= 3.11")
    from packaging.requirements import Requirement

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    needed = {Requirement(r).name.lower() for r in meta["build-system"]["requires"]}
    dev = {Requirement(r).name.lower() for r in meta["project"]["optional-dependencies"]["dev"]}
    assert needed <= dev, f"missing from the dev extra: {sorted(needed - dev)}"


def test_wheel_contains_kernels_cl(wheel):
    """The wheel holds wvp/kernels_cl/__init__.py and every .cl file of the checkout."""
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f"wvp/kernels_cl/{p.name}" for p in (ROOT / "kernels_cl").glob("*.cl")} | {
        "wvp/kernels_cl/__init__.py"
    }
    assert len(expected) > 1
    assert expected <= names, sorted(expected - names)


def test_wheel_contains_demo_scene(wheel):
    """The wheel ships the demo stage (scenes/demo.usda as wvp/demo_scenes), so `wvp demo` works installed."""
    assert "wvp/demo_scenes/demo.usda" in set(zipfile.ZipFile(wheel).namelist())


def test_wheel_contains_report_schema(wheel):
    """The wheel ships the report's JSON Schema, which wvp.pipeline.report_schema() loads."""
    assert "wvp/schemas/report-1.schema.json" in set(zipfile.ZipFile(wheel).namelist())


def test_installed_wheel_backend_finds_its_kernels(wheel, tmp_path):
    """After pip install of the wheel into a fresh venv, wvp.opencl loads the kernels from that install (through
    importlib.resources) and, when an OpenCL device is present, builds them and corrects a bent cylinder."""
    env = tmp_path / "env"
    # PYTHONPATH (a checkout on it) would make pip see wvp as installed and python import the checkout
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True)
    python = env / ("Scripts/python.exe" if sys.platform == "win32" else "bin/python")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "install",
            "--no-deps",
            "--no-index",
            "-q",
            str(wheel),
        ],
        check=True,
        env=clean,
    )
    deps = [*site.getsitepackages(), sysconfig.get_paths()["purelib"]]
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.extend({deps!r})  # numpy, pyopencl, warp ... after the fresh env's own site-packages
        from pathlib import Path
        import wvp, wvp.opencl as ocl, wvp.opencl.runtime as cl
        env = Path({str(env)!r}).resolve()
        assert env in Path(wvp.__file__).resolve().parents, wvp.__file__
        folder = Path(str(cl._kernels_dir())).resolve()
        assert env in folder.parents, folder
        assert "kernel void VolumeComputation(" in cl.kernel_source()
        try:
            import pyopencl
            pyopencl.get_platforms()
        except Exception as exc:
            print("NO-OPENCL", exc)
            raise SystemExit(0)
        import numpy as np
        from wvp import scenes
        points, counts, indices = scenes.capped_cylinder(16, 24)
        topo = wvp.Topology.from_faces(counts, indices, weld_points=points)
        res = ocl.correct_points(scenes.lbs_bend(points, frames=3), topo, device="opencl")
        err = np.abs(res.volume_after / res.target_volume - 1).max()
        assert err < 1e-6, err
        print("OK", folder)
        """
    )
    proc = subprocess.run(
        [str(python), "-c", script], check=False, capture_output=True, text=True, cwd=tmp_path, env=clean
    )
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    if "NO-OPENCL" in proc.stdout:
        pytest.skip(f"kernels found in the installed wheel; no OpenCL platform to run them: {proc.stdout}")
    assert proc.stdout.startswith("OK"), proc.stdout


def test_wheel_contains_usdview_plugin(wheel):
    """The wheel ships the usdview plugin with its plugInfo.json (PXR_PLUGINPATH_NAME points at it)."""
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"wvp/usdview/__init__.py", "wvp/usdview/plugInfo.json"} <= names
