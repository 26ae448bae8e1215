"""3-D particle image velocimetry on reconstructed volumes (paper §4; docs/piv.md).

:mod:`lftrain.piv.core` the correlator (multi-pass FFT cross-correlation, symmetric window
deformation, sub-voxel fit, normalised median test); :mod:`lftrain.piv.field` the vector field
with its coordinates, read from volumes and written to HDF5, VTK and a picture;
:mod:`lftrain.piv.synthetic` volume pairs of known displacement.
"""
