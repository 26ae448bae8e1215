"""3-D particle image velocimetry on reconstructed volumes (paper §4; docs/piv.md).

:mod:`lftrain.piv.core` the correlator (multi-pass FFT cross-correlation, symmetric window
deformation, sub-voxel fit, normalised median test); :mod:`lftrain.piv.field` the vector field
with its coordinates, read from volumes and written to HDF5, VTK and a picture;
:mod:`lftrain.piv.synthetic` volume pairs of known displacement (on :mod:`lfsim.fields.flows`);
:mod:`lftrain.piv.pairs` pair shards -> volume pairs by any method of
:mod:`lftrain.methods.registry`; ``lftrain evaluate --flows``: :mod:`lftrain.piv.evaluate`
(the entry) -> :mod:`lftrain.piv.flows_protocol` (what is reconstructed and scored) ->
:mod:`lftrain.piv.flows_report` and :mod:`lftrain.piv.flows_figures`.
"""
