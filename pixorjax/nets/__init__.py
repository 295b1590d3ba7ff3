"""The networks (flax NNX): PixOrNet+OpNet (:mod:`.pixornet`) and the super-resolution
network (:mod:`.sr`)."""
