"""Fixtures shared across test modules."""

import os
from pathlib import Path

import pytest

from roxdrive.ray_world_model import start_local_ray

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray for the test session (bound to 127.0.0.1, no dashboard, no usage statistics, 2 CPUs), whose
    actors can import tests/ (``ray_models``); shut down at the end, and no Ray process may be left. Skips where
    ray is not installed."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # 127.0.0.1 stays the node's address
    ray = pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")  # the ray extra's (a dev-only install collects every other test)
    path = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(TESTS), *filter(None, [path])])
    start_local_ray(num_cpus=2, object_store_memory=200 * 1024**2)
    assert [node["NodeManagerAddress"] for node in ray.nodes()] == ["127.0.0.1"]
    yield ray
    started = psutil.Process().children(recursive=True)
    ray.shutdown()
    if path is None:
        del os.environ["PYTHONPATH"]
    else:
        os.environ["PYTHONPATH"] = path
    _, alive = psutil.wait_procs(started, timeout=30)
    left = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert not left, f"Ray processes left after shutdown: {[(p.pid, p.name()) for p in left]}"
