"""What the renderers take: seeded random particle fields (:mod:`.particles`), known 3-D flows
(:mod:`.flows`) and the image pairs they advect (:mod:`.pairs`)."""
