"""Tests on 8 simulated CPU devices: run by tests/test_multidevice.py in a subprocess
with ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` (set before jax starts);
skipped in a process with fewer devices."""

from pathlib import Path

import jax
import pytest

DEVICES = 8


def pytest_collection_modifyitems(config, items):
    if jax.device_count() >= DEVICES:
        return
    skip = pytest.mark.skip(reason=f"needs {DEVICES} devices (tests/test_multidevice.py "
                                   "runs these in a subprocess with simulated devices)")
    here = Path(__file__).resolve().parent
    for item in items:
        if here in Path(str(item.fspath)).resolve().parents:
            item.add_marker(skip)
