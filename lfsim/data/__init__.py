"""Rendered images as data: the sensor noise models (:mod:`.noise`), the versioned shard format
that is the only contract with lftrain (:mod:`.shards`) and runs of samples into shards
(:mod:`.dataset`)."""
