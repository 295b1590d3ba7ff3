"""Jitted rendering factories: exact DVR, samples, recomposite and contributions
(:mod:`.exact`), the network renderer, partial images, and renders over a device mesh."""
