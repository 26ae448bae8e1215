"""lftrain: from lfsim's shards to the LF-DNN.

Stages, one module each (``docs/decode.md``): :mod:`lftrain.shards` (reading lfsim's shards and
raw images), :mod:`lftrain.decode` (raw image -> sub-aperture views, paper Eq. 7-8),
:mod:`lftrain.calibrate` (sub-image centres from a white image), :mod:`lftrain.targets` (particle
table -> voxel volume), :mod:`lftrain.dataset` (a torch Dataset with the paper's noise
augmentation and the 70/15/15 split). :mod:`lftrain.reference` holds slow exact references for
tests and benchmarks.

Importing lftrain never imports Mitsuba or Dr.Jit (DESIGN.md §1); submodules are imported on use.
"""
