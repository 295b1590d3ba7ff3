"""The networks (flax NNX): PixOrNet+OpNet (:mod:`.pixornet`), the super-resolution
network (:mod:`.sr`) and their parameter count (:mod:`.params`)."""
