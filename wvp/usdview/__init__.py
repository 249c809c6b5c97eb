"""usdview plugin: a "wvp" menu with "Correct volume" and "Show displacement" for the open stage.

A usdview ``PluginContainer``, registered through this folder's ``plugInfo.json`` (point
``PXR_PLUGINPATH_NAME`` at the folder: ``python -m wvp.usdview`` prints it). Both commands run
:func:`wvp.correct_stage` on usdview's stage and author into its session layer, so nothing on disk
changes (File ▸ Save Overrides As… keeps the result): "Correct volume" the corrected points, "Show
displacement" those and the QC primvars, whose ``displayColor`` heat map usdview draws.

Like every usdview plugin this package imports ``pxr`` (the one exception to wvp's rule that only
:mod:`wvp.usd` does). Without usdview (usd-core ships none) a stand-in base class of the same TfType
name keeps the module importable, so the plugin registers and runs headless in the tests.
"""

from __future__ import annotations

from pathlib import Path

from pxr import Tf

try:
    from pxr.Usdviewq.plugin import PluginContainer
except ImportError:  # no usdview in this interpreter: the same TfType, defined here

    class PluginContainer:
        """Stand-in of ``pxr.Usdviewq.plugin.PluginContainer`` (same TfType name) for headless use."""

        def registerPlugins(self, plugRegistry, plugCtx):  # usdview's method names
            raise NotImplementedError

        def configureView(self, plugRegistry, plugUIBuilder):
            raise NotImplementedError

    PluginContainer.__module__ = "pxr.Usdviewq.plugin"
    Tf.Type.Define(PluginContainer)

__all__ = ["WvpPluginContainer", "correct_open_stage", "plugin_path"]

#: The menu and its items, as usdview shows them ("wvp ▸ Correct volume").
MENU = "wvp"
ITEMS = (("wvp.correctVolume", "Correct volume", False), ("wvp.showDisplacement", "Show displacement", True))


def plugin_path() -> Path:
    """The folder holding ``plugInfo.json``: the value for ``PXR_PLUGINPATH_NAME``."""
    return Path(__file__).resolve().parent


def correct_open_stage(usdview_api, *, qc: bool, device: str | None = None):
    """Correct ``usdview_api.stage`` into its session layer (with the QC primvars for ``qc``) and print
    a one-line summary on usdview's status bar. Returns the :class:`wvp.pipeline.Report`."""
    import wvp
    from wvp.cli import resolve_device

    stage = usdview_api.stage
    report = wvp.correct_stage(
        stage, layer=stage.GetSessionLayer(), qc=qc, device=device or resolve_device("auto")
    )
    done = [m for m in report.meshes if m.status == "corrected"]
    worst = max((m.max_relative_error("before") for m in done), default=float("nan"))
    text = (f"wvp: corrected {len(done)} mesh(es) into the session layer; worst volume error {worst:.2%} "
            f"-> {max((m.max_relative_error() for m in done), default=float('nan')):.1e}")
    if qc:
        text += "; displayColor shows the displacement (blue 0 .. red the largest)"
    print_status = getattr(usdview_api, "PrintStatus", None)
    if print_status is not None:
        print_status(text)
    return report


class WvpPluginContainer(PluginContainer):
    """Registers the two commands and puts them in the "wvp" menu."""

    def registerPlugins(self, plugRegistry, plugCtx):  # usdview's method names
        self._commands = [
            plugRegistry.registerCommandPlugin(
                name, label, (lambda api, qc=qc: correct_open_stage(api, qc=qc)),
                f"wvp: {label.lower()} of the animated meshes (authored into the session layer)")
            for name, label, qc in ITEMS
        ]

    def configureView(self, plugRegistry, plugUIBuilder):
        menu = plugUIBuilder.findOrCreateMenu(MENU)
        for command in self._commands:
            menu.addItem(command)


Tf.Type.Define(WvpPluginContainer)
