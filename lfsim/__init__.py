"""lfsim: the plenoptic camera and its raw images, one folder a stage.

:mod:`lfsim.common` (settings, errors, outputs, units) -> :mod:`lfsim.camera` (config, optics,
grids, geometry) -> :mod:`lfsim.fields` (particles, flows, pairs) -> :mod:`lfsim.renderers`
(Mitsuba scene and kernels, the exact analytic tracer) -> :mod:`lfsim.data` (noise, shards,
datasets) -> :mod:`lfsim.tools` (PSF cross-check, white image, inspection) -> :mod:`lfsim.cli`.
A module imports only from its own folder and the folders before it (tests/test_layout.py).
"""
