"""lftrain: from lfsim's shards to the LF-DNN and its baselines, one folder a stage.

:mod:`lftrain.data` (shards and camera images -> sub-aperture views, calibration, voxel targets,
the training samples) -> :mod:`lftrain.lfdnn` (the network, its loss, training, checkpoints,
reconstruction) and :mod:`lftrain.methods` (MART / PR-MART on the weight matrix, the registry of
every method) -> :mod:`lftrain.evaluate` (metrics, positions, the protocol, reports) and
:mod:`lftrain.piv` (3-D PIV of reconstructed volume pairs); :mod:`lftrain.common` holds the
outputs, :mod:`lftrain.cli` the commands.

Importing lftrain never imports Mitsuba or Dr.Jit (DESIGN.md §1); submodules are imported on use.
"""
