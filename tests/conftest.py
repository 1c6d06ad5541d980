"""Fixtures shared by the test packages."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray with 2 CPUs for one test module (its start takes several seconds: few modules use it)."""
    ray = pytest.importorskip("ray", reason="the Ray tests need the extra: pip install 'crispdrive[ray]'")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    ray.shutdown()
