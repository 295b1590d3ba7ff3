"""Pure maths: the volume, the camera and its rays, transfer functions (colour groups), DVR
(Eq. 1, 2, 4), empty-space grids, image metrics, memory limits and shape buckets."""
