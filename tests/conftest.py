"""Fixtures shared by the test packages."""

from __future__ import annotations

import os

import pytest

RAY_START_TRIES = 3


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray with 2 CPUs for one test module (its start takes several seconds: few modules use it).

    On a loaded machine Ray's node can fail to start (its raylet gives the dashboard agent a short window to report
    its ports): the start is tried again, with a longer agent window where this Ray honours it."""
    ray = pytest.importorskip("ray", reason="the Ray tests need the extra: pip install 'crispdrive[ray]'")
    os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")
    if ray.is_initialized():
        ray.shutdown()
    for attempt in range(RAY_START_TRIES):
        try:
            ray.init(num_cpus=2, include_dashboard=False)
            break
        except Exception:
            ray.shutdown()
            if attempt == RAY_START_TRIES - 1:
                raise
    yield ray
    ray.shutdown()
