"""Small committed USD stages (installed as the package data ``wvp.demo_scenes``); ``make_scenes.py``
regenerates them from :mod:`wvp.demo`."""
