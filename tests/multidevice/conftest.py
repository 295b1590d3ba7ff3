"""Tests on 8 simulated CPU devices: run by tests/test_multidevice.py in a subprocess
with ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` (set before jax starts);
skipped in a process with fewer devices."""

import jax
import pytest

DEVICES = 8


def pytest_collection_modifyitems(config, items):
    if jax.device_count() >= DEVICES:
        return
    skip = pytest.mark.skip(reason=f"needs {DEVICES} devices (tests/test_multidevice.py "
                                   "runs these in a subprocess with simulated devices)")
    for item in items:
        if "multidevice" in str(item.fspath):
            item.add_marker(skip)
