"""Shared pytest fixtures.

Every process that may use rclpy keeps DDS discovery on this machine and gets its own domain:
the environment is set in ``pytest_configure`` (before any test imports rclpy) and passed on to
subprocesses by ``ros_env``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def _domain_for(pid: int) -> int:
    return 1 + pid % 100


def pytest_configure(config: pytest.Config) -> None:
    # OpenMP threads that spin while waiting starve the other processes a test starts (node,
    # replay) on a small machine: a 0.4 s forward took 14 s with spinning threads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = str(_domain_for(os.getpid()))
    os.environ.setdefault("ROS_LOG_DIR", str(Path(os.environ.get("TMPDIR", "/tmp")) / f"zipmvs-ros-log-{os.getpid()}"))
    fastdds = REPO / "config" / "fastdds.xml"
    if fastdds.exists():
        os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds))


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for a subprocess that runs rclpy: localhost discovery, this run's domain."""
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"]
    return env


@pytest.fixture
def shared_data() -> Path:
    """Path of ../shared/data; tests that need it skip cleanly where it is absent."""
    if not SHARED_DATA.exists():
        pytest.skip("../shared/data is not present on this machine")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> Iterator[None]:
    """Many tests call torch.set_num_threads(1) (the build machine's cores are shared); without
    this the setting leaked into every later test in the process, so a test's float32 rounding
    depended on which tests ran before it."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)
