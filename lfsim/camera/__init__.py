"""The camera model (one of it, docs/conventions.md): the TOML config (:mod:`.config`), the
optics derived from it and its consistency check (:mod:`.optics`), the lens, pixel and voxel
grids (:mod:`.grids`) and the disc-rectangle area integrals (:mod:`.geometry`). numpy only:
never Mitsuba or torch."""
