"""What a TD looks at: `wvp plot`, `wvp preview`, the usdview plugin (headless), the Solaris recipe."""

from __future__ import annotations

import re
import sys
import types

import numpy as np
import pytest
from usd_helpers import REPO

pytest.importorskip("pxr", reason="usd-core is not installed")
from pxr import Plug, Sdf, Tf, Usd

import wvp
from wvp.cli import main

DEMO = REPO / "scenes" / "demo.usda"
PLUGIN_DIR = REPO / "wvp" / "usdview"


@pytest.fixture(scope="module")
def corrected_demo(tmp_path_factory):
    """The demo corrected by the CLI: (OUT.usda, report JSON)."""
    folder = tmp_path_factory.mktemp("demo")
    out, report = folder / "demo.usda", folder / "report.json"
    assert main(["correct", str(DEMO), "-o", str(out), "--device", "cpu", "--report", str(report), "-q"]) == 0
    return out, report


def _png(path):
    from PIL import Image

    with Image.open(path) as image:
        assert image.format == "PNG"
        return np.asarray(image.convert("RGB"), dtype=np.int16)


def test_plot_writes_a_volume_png(corrected_demo, tmp_path, capsys):
    """`wvp plot REPORT.json -o volume.png` writes a PNG of one panel per mesh (8 × 2.6 in a panel at
    100 dpi) with drawn content, not a blank canvas."""
    pytest.importorskip("matplotlib", reason="the plot extra (matplotlib) is not installed")
    png = tmp_path / "volume.png"
    assert main(["plot", str(corrected_demo[1]), "-o", str(png)]) == 0
    assert f"wrote {png}" in capsys.readouterr().out
    pixels = _png(png)
    assert pixels.shape == (520, 800, 3), pixels.shape
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50
    red = (pixels[..., 0] > 150) & (pixels[..., 1] < 100) & (pixels[..., 2] < 100)  # the "before" curve
    assert red.sum() > 200, red.sum()


@pytest.mark.parametrize("name", ["bad.json", "not-a-report.json", "demo.usda", "missing.json"])
def test_plot_of_a_file_that_is_no_report_is_one_line(tmp_path, capsys, name):
    """`wvp plot` of broken JSON, JSON of something else, a USD stage or a missing file exits 1 with one
    line naming the file and saying it is not a readable wvp report; no PNG is written."""
    path = tmp_path / name
    if name == "bad.json":
        path.write_text("{bad")
    elif name == "not-a-report.json":
        path.write_text('[{"meshes": []}]')
    elif name == "demo.usda":
        path.write_bytes(DEMO.read_bytes())
    rc = main(["plot", str(path), "-o", str(tmp_path / "v.png")])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert err.startswith(f"wvp: error: {path}: not a readable wvp report ("), err
    assert not (tmp_path / "v.png").exists()


def test_preview_strip_shows_the_correction(corrected_demo, tmp_path, capsys):
    """`wvp preview IN OUT -o strip.png --frames 12,24` renders rows × (input | corrected | heat map):
    the size is 3·width × rows·height, the input and corrected panels differ where the mesh moved (below
    the labels), the rest-pose row's panels differ only in their labels, and the heat map is warm where
    the displacement is largest."""
    pytest.importorskip("PIL", reason="the preview extra (Pillow) is not installed")
    png = tmp_path / "strip.png"
    args = ["preview", str(DEMO), str(corrected_demo[0]), "-o", str(png), "--frames", "1,18",
            "--width", "160", "--height", "120"]
    assert main(args) == 0
    assert f"wrote {png}" in capsys.readouterr().out
    pixels = _png(png)
    assert pixels.shape == (240, 480, 3), pixels.shape
    label = 16  # rows of pixels the panel labels use
    rest, bent = pixels[label:120], pixels[120 + label:]
    panel = [slice(0, 160), slice(160, 320), slice(320, 480)]
    assert np.array_equal(rest[:, panel[0]], rest[:, panel[1]])  # time code 1 is the rest pose
    moved = np.abs(bent[:, panel[0]] - bent[:, panel[1]]).sum(axis=2) > 0
    assert moved.sum() > 20, moved.sum()
    assert len(np.unique(bent[:, panel[0]].reshape(-1, 3), axis=0)) > 20  # shaded, not flat
    heat = bent[:, panel[2]]
    assert (heat[..., 0] > heat[..., 2] + 60).any() and (heat[..., 2] > heat[..., 0] + 60).any()


def test_picture_commands_name_the_missing_extra(corrected_demo, tmp_path, capsys, monkeypatch):
    """Without Pillow / matplotlib the commands exit 1 with the pip command to run, and write nothing."""
    import builtins

    real_import = builtins.__import__

    def without_extras(name, *args, **kwargs):
        if name.split(".")[0] in ("PIL", "matplotlib"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_extras)
    rc = main(["preview", str(DEMO), str(corrected_demo[0]), "-o", str(tmp_path / "s.png")])
    assert rc == 1 and "pip install 'wvp[preview]'" in capsys.readouterr().err
    rc = main(["plot", str(corrected_demo[1]), "-o", str(tmp_path / "v.png")])
    assert rc == 1 and "pip install 'wvp[plot]'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


class _UsdviewStandIn:
    """Records what a PluginContainer registers, as usdview's plugin registry and UI builder do."""

    def __init__(self, stage):
        self.commands, self.menus, self.status = {}, {}, []
        self.stage = stage  # the usdviewApi part the plugin uses

    def registerCommandPlugin(self, name, display_name, callback, description=""):
        command = types.SimpleNamespace(name=name, displayName=display_name, callback=callback)
        self.commands[name] = command
        return command

    def findOrCreateMenu(self, name):
        return self.menus.setdefault(name, types.SimpleNamespace(items=[], addItem=None))

    def PrintStatus(self, text):
        self.status.append(text)


def _demo_stage():
    stage = Usd.Stage.CreateInMemory("usdview.usda")
    stage.GetRootLayer().TransferContent(Sdf.Layer.FindOrOpen(str(DEMO)))
    return stage


def test_usdview_plugin_registers_and_runs_headless():
    """plugInfo.json registers wvp.usdview.WvpPluginContainer as a usdview PluginContainer through
    Plug.Registry; loading the plugin gives the container, which adds "wvp ▸ Correct volume" and
    "wvp ▸ Show displacement"; run on a stand-in usdviewApi, they author the corrected points (and the
    heat map) into the stage's session layer and leave the root layer as it was."""
    registry = Plug.Registry()
    registry.RegisterPlugins(str(PLUGIN_DIR))
    base = Tf.Type.FindByName("pxr.Usdviewq.plugin.PluginContainer")
    container_type = Tf.Type.FindByName("wvp.usdview.WvpPluginContainer")
    assert container_type in registry.GetAllDerivedTypes(base)
    plugin = registry.GetPluginForType(container_type)
    assert plugin.name == "wvp.usdview" and plugin.isPythonModule
    plugin.Load()
    container = container_type.pythonClass()
    stage = _demo_stage()
    root_before = stage.GetRootLayer().ExportToString()
    usdview = _UsdviewStandIn(stage)
    container.registerPlugins(usdview, usdview)
    menu_items = []
    menu = usdview.findOrCreateMenu("wvp")
    menu.addItem = menu_items.append
    container.configureView(usdview, usdview)
    assert [(c.displayName) for c in menu_items] == ["Correct volume", "Show displacement"]
    assert list(usdview.menus) == ["wvp"]

    menu_items[0].callback(usdview)
    session = stage.GetSessionLayer()
    mesh = "/Demo/TwistCache"
    assert session.ListTimeSamplesForPath(f"{mesh}.points") and not session.GetAttributeAtPath(
        f"{mesh}.primvars:displayColor")
    menu_items[1].callback(usdview)
    colors = stage.GetPrimAtPath(mesh).GetAttribute("primvars:displayColor").Get(18)
    assert colors is not None and len(colors) == len(stage.GetPrimAtPath(mesh).GetAttribute("points").Get(18))
    assert stage.GetRootLayer().ExportToString() == root_before
    assert len(usdview.status) == 2 and "corrected 2 mesh(es)" in usdview.status[0], usdview.status


def _houdini_snippet() -> str:
    text = (REPO / "docs" / "studio.md").read_text()
    (block,) = [b for b in re.findall(r"```python\n(.*?)```", text, re.DOTALL) if "wvp Python LOP" in b]
    return block


def test_houdini_python_lop_recipe_runs_on_a_plain_stage(monkeypatch):
    """docs/studio.md's Python LOP, run as plain Python with a stand-in `hou` (editableStage(): a stage
    whose edit target is a layer stronger than the shot, as a LOP's active layer), one cook per frame,
    leaves in that layer the samples of a batch correction."""
    stage = _demo_stage()
    active = Sdf.Layer.CreateAnonymous("lop-active.usda")
    stage.GetSessionLayer().subLayerPaths.append(active.identifier)
    stage.SetEditTarget(Usd.EditTarget(active))
    frame = {"now": 1.0}
    node = types.SimpleNamespace(editableStage=lambda: stage)
    hou = types.SimpleNamespace(pwd=lambda: node, frame=lambda: frame["now"])
    monkeypatch.setitem(sys.modules, "hou", hou)
    code = compile(_houdini_snippet(), "docs/studio.md (Python LOP)", "exec")
    for t in (12.0, 24.0):
        frame["now"] = t
        exec(code, {})  # noqa: S102 (the documented snippet is the test)
    other = _demo_stage()  # a batch correction of the same shot, in a stage of its own
    batch = Sdf.Layer.CreateAnonymous("batch.usda")
    other.GetSessionLayer().subLayerPaths.append(batch.identifier)
    wvp.correct_stage(other, layer=batch, device="cpu")
    for mesh in ("/Demo/SkinnedBend/Mesh", "/Demo/TwistCache"):
        path = Sdf.Path(mesh).AppendProperty("points")
        assert list(active.ListTimeSamplesForPath(path)) == [12.0, 24.0]
        for t in (12.0, 24.0):
            got, want = active.QueryTimeSample(path, t), batch.QueryTimeSample(path, t)
            assert np.array_equal(np.asarray(got), np.asarray(want)), (mesh, t)
