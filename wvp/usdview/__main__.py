"""``python -m wvp.usdview``: print the folder to put on ``PXR_PLUGINPATH_NAME``."""

from . import plugin_path

print(plugin_path())
