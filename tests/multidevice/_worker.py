"""One process of tests/test_multiprocess.py: joins a 2-process JAX runtime on
localhost (2 CPU devices each), renders the test view with its rays sharded and with
its volume bricked over all 4 devices, and saves what this process holds of each."""

import sys

import jax

pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
jax.config.update("jax_num_cpu_devices", 2)
jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2,
                           process_id=pid)

import numpy as np  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.renderer.mesh import device_mesh  # noqa: E402
from pixorjax.renderer.sharded import (  # noqa: E402
    make_bricked_render_fn,
    make_sharded_render_fn,
    shard_volume,
)

assert jax.process_count() == 2 and jax.device_count() == 4
vol = pj.make_scene("tooth", resolution=24, seed=0)
tf = pj.random_tf(jax.random.key(0), pj.default_palette(vol), alpha_max=0.5)
cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(20, 17))
mesh = device_mesh()
rays = make_sharded_render_fn(mesh=mesh)(vol, cam, tf)
bricks = make_bricked_render_fn(mesh=mesh)(shard_volume(vol, mesh), cam, tf)
np.savez(out, rays=np.asarray(rays.addressable_data(0)),
         bricks=np.asarray(bricks.addressable_data(0)))
