"""Benchmarks and paper experiments: camera paths, scale, the VTK peer, super-resolution."""
