"""lftrain's shared outputs: folders written whole (:mod:`.outputs`), figures (:mod:`.plots`)
and VTK image data (:mod:`.vtk`)."""
