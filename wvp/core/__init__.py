"""The correction core: settings, the corrector with its one loop, and the launch schedules.

- :mod:`wvp.core.settings`: :class:`CorrectionSettings` and the command-line flags of its fields;
- :mod:`wvp.core.corrector`: :class:`VolumeCorrector` (buffers, stop test, the loop) and
  :class:`CorrectionResult`;
- :mod:`wvp.core.schedules`, :mod:`wvp.core.vertex_major`: how a pass maps onto a device.
"""
