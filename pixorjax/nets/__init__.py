"""The networks (flax NNX): PixOrNet+OpNet (:mod:`.pixornet`), the learned ray embedding
(:mod:`.metric`), the super-resolution network (:mod:`.sr`) and their parameter count
(:mod:`.params`)."""
