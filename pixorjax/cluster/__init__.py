"""Ray classification: k-means backends (:mod:`.kmeans`), clustering and assignment
(:mod:`.clustering`), interpolation, and Algorithm 1's cluster renderer (:mod:`.algorithm1`)."""
