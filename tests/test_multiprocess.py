"""The multi-process path: two processes on localhost joined by
``jax.distributed.initialize`` (CPU collectives over gloo) render one image over their 4
devices; each process ends with the image one process renders alone."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import pixorjax as pj

WORKER = Path(__file__).resolve().parent / "multidevice" / "_worker.py"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.xdist_group("multidevice")
def test_two_processes_render_the_one_process_image(tmp_path):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [subprocess.Popen([sys.executable, str(WORKER), str(i), str(port),
                               str(tmp_path / f"p{i}.npz")], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(x[-3000:] for x in logs)
    vol = pj.make_scene("tooth", resolution=24, seed=0)
    tf = pj.random_tf(jax.random.key(0), pj.default_palette(vol), alpha_max=0.5)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(20, 17))
    ref = np.asarray(pj.make_render_fn()(vol, cam, tf))
    assert ref[..., 3].max() > 0.3
    for i in range(2):
        got = np.load(tmp_path / f"p{i}.npz")
        for name in ("rays", "bricks"):
            np.testing.assert_allclose(got[name], ref, rtol=0, atol=1e-5, err_msg=name)
