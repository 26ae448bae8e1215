"""From raw images to training pairs: shards and camera images (:mod:`.shards`, :mod:`.images`,
:mod:`.series`), sub-aperture decoding (:mod:`.decode`) and its calibration from a white image
(:mod:`.calibrate`), voxel targets (:mod:`.targets`), and the two sources of (views, target)
samples, pre-rendered shards (:mod:`.dataset`) and fields rendered on the fly (:mod:`.synthetic`)."""
