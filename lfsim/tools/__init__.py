"""Tools around the renderers: the PSF cross-check (:mod:`.psf`), the white image
(:mod:`.white`) and shard inspection (:mod:`.inspect`)."""
