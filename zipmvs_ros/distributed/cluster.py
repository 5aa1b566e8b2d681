"""Connecting to Ray for ``--ray``: a local loopback-only instance, or an existing cluster by address.

A local instance (``local`` / ``local:N``) binds its head and workers to 127.0.0.1, starts no
dashboard, and sends no usage statistics. ``auto`` joins the cluster ``ray start --head`` runs on
this machine; ``host:port`` (or ``ray://host:port``) joins that head. Usage statistics are turned
off in this process's environment (``RAY_USAGE_STATS_ENABLED=0``) before Ray is imported.
"""
from __future__ import annotations

import importlib.util
import logging
import os
from dataclasses import dataclass
from types import ModuleType

from zipmvs_ros.errors import DistributedError

LOG = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
INSTALL_HINT = "pip install '.[distributed]' (from the repository) or pip install 'ray>=2.60,<3'"


def ray_available() -> bool:
    """True when the ``ray`` package can be imported."""
    return importlib.util.find_spec("ray") is not None


def import_ray() -> ModuleType:
    """``ray``, with usage statistics off (DistributedError when it is not installed)."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    try:
        import ray
    except ImportError as err:
        raise DistributedError(f"Ray is not installed: {INSTALL_HINT}") from err
    return ray


@dataclass(frozen=True)
class RaySpec:
    """What ``--ray`` asked for.

    Attributes:
        address: None for a new local instance, else what ``ray.init(address=...)`` gets.
        num_cpus: CPUs of a local instance (None: all of this machine's).
    """

    address: str | None
    num_cpus: int | None = None

    @property
    def local(self) -> bool:
        """True for a new instance on this machine's loopback."""
        return self.address is None

    @property
    def loopback(self) -> bool:
        """True when every Ray process involved runs on this machine."""
        if self.address is None or self.address == "auto":
            return True
        host = self.address.split("://")[-1].rsplit(":", 1)[0]
        return host in ("127.0.0.1", "localhost")


def parse_spec(text: str) -> RaySpec:
    """``local`` / ``local:N`` / ``auto`` / ``host:port`` / ``ray://host:port`` -> :class:`RaySpec`."""
    text = text.strip()
    if text == "local":
        return RaySpec(address=None)
    if text.startswith("local:"):
        count = text.split(":", 1)[1]
        if not count.isdigit() or int(count) < 1:
            raise DistributedError(f"--ray local:N needs a positive CPU count N, got {text!r}")
        return RaySpec(address=None, num_cpus=int(count))
    if text == "auto":
        return RaySpec(address="auto")
    tail = text.split("://", 1)[-1]
    host, _, port = tail.rpartition(":")
    if not host or not port.isdigit():
        raise DistributedError(f"--ray expects local, local:N, auto or HOST:PORT of a Ray head, got {text!r}")
    return RaySpec(address=text)


def connect(spec: RaySpec, verbose: bool = False) -> ModuleType:
    """Start or join Ray as ``spec`` says; return the ``ray`` module (connected).

    Raises:
        DistributedError: Ray is missing or the cluster cannot be reached.
    """
    ray = import_ray()
    level = logging.INFO if verbose else logging.WARNING
    kwargs: dict = {"logging_level": level, "log_to_driver": True}
    if spec.local:
        kwargs.update(num_cpus=spec.num_cpus, include_dashboard=False, _node_ip_address=LOOPBACK)
    else:
        kwargs.update(address=spec.address)
        if spec.loopback and not spec.address.startswith("ray://"):
            kwargs["_node_ip_address"] = LOOPBACK
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as err:
        if spec.local:
            raise DistributedError(f"cannot start a local Ray instance: {err}") from err
        hint = ""
        if os.environ.get("RAY_AUTH_MODE") is None:
            hint = ("; if the cluster uses token authentication (the default of `ray start`), set RAY_AUTH_MODE=token "
                    "and give its token (~/.ray/auth_token, RAY_AUTH_TOKEN_PATH or RAY_AUTH_TOKEN)")
        raise DistributedError(f"cannot reach the Ray cluster at {spec.address}: {err}{hint}") from err
    LOG.info("Ray %s: %s", "started on 127.0.0.1" if spec.local else f"joined {spec.address}",
             {k: v for k, v in ray.cluster_resources().items() if k in ("CPU", "GPU")})
    return ray
