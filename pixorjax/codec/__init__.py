"""The lossless codec of cluster-rendered images (paper Sec. 3.5.2), numpy only."""
