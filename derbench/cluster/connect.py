"""Joining a Ray cluster: the optional extra, its version range, and the checks made before any
work is sent (an address that answers, enough CPUs for the workers, derbench on every node).

``--ray`` without an address starts a private cluster on this machine, bound to the loopback
address ``127.0.0.2``: Ray would otherwise bind it to the machine's interface address, and it
rewrites ``127.0.0.1`` / ``localhost`` to that address too (measured on Ray 2.60.1; see
docs/scale-out.md). With an address, derbench joins the cluster there and leaves it running.
"""

from __future__ import annotations

import math
import os
import socket
from dataclasses import dataclass, field
from typing import Any

from derbench.errors import DerbenchError

__all__ = [
    "LOOPBACK_HEAD",
    "RAY_VERSIONS",
    "Cluster",
    "RaySettings",
    "connect",
    "node_versions",
    "require_ray",
]

#: Ray versions derbench is tested on, ``[low, high)``; the same range as ``derbench[ray]``.
RAY_VERSIONS = ((2, 60), (2, 62))
#: Where a private local cluster binds (never 127.0.0.1, which Ray rewrites).
LOOPBACK_HEAD = "127.0.0.2"
_EXTRA = "pip install 'derbench[ray]'"


def require_ray(version: str | None = None):
    """Import Ray, or one :class:`DerbenchError` naming the extra; refuse versions outside
    :data:`RAY_VERSIONS` (``version`` overrides the installed one, for tests)."""
    try:
        import ray
    except ImportError:
        raise DerbenchError(f"--ray needs Ray, an optional extra of derbench: {_EXTRA}") from None
    version = version or ray.__version__
    try:
        have = tuple(int(part) for part in version.split(".")[:2])
    except ValueError:
        raise DerbenchError(f"cannot read Ray's version {version!r}") from None
    (lo, hi) = RAY_VERSIONS
    if not lo <= have < hi:
        raise DerbenchError(
            f"Ray {version} is outside the range derbench supports "
            f"({lo[0]}.{lo[1]} <= ray < {hi[0]}.{hi[1]}): {_EXTRA}"
        )
    return ray


@dataclass(frozen=True)
class RaySettings:
    """Where and how wide to run: ``--ray [ADDRESS] --workers K``.

    Args:
        address: ``host:port`` of a running cluster's head (GCS); ``None`` or ``"local"``
            starts a private cluster on this machine.
        workers: ``K``, the number of rollout workers (Ray actors); ``None``: this machine's
            CPU count, at most the rollout's units (:func:`derbench.algos.run.resolve_workers`).
        worker_cpus: CPUs Ray reserves for each worker.
    """

    address: str | None = None
    workers: int | None = None  # None: this machine's CPUs, at most the rollout's units
    worker_cpus: float = 1.0

    def __post_init__(self) -> None:
        if self.workers is not None and (
            not isinstance(self.workers, int) or isinstance(self.workers, bool) or self.workers <= 0
        ):
            raise DerbenchError(f"--workers must be a positive integer, got {self.workers!r}")
        if not self.worker_cpus > 0:
            raise DerbenchError(f"worker CPUs must be > 0, got {self.worker_cpus!r}")
        if self.address not in (None, "local"):
            _host_port(self.address)

    @property
    def local(self) -> bool:
        return self.address in (None, "local")


@dataclass
class Cluster:
    """A connection made by :func:`connect`; :meth:`close` ends what it started and nothing
    else (a private cluster is stopped; a joined one is only disconnected from)."""

    settings: RaySettings
    owned: bool  # this connection called ray.init
    nodes: dict[str, str] = field(default_factory=dict)  # node ip -> derbench version

    def close(self) -> None:
        if self.owned:
            import ray

            ray.shutdown()
            self.owned = False

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DerbenchError(f"Ray address must be HOST:PORT, got {address!r}")
    return host, int(port)


def _reachable(address: str, timeout: float = 5.0) -> None:
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as err:
        raise DerbenchError(
            f"no Ray cluster answers at {address} ({err.strerror or err}); start one with "
            "`ray start --head` (docs/scale-out.md) or drop the address for a private one"
        ) from None


def node_versions() -> dict[str, str | None]:
    """``{node ip: derbench version}`` of every alive node (``None`` where derbench does not
    import), from one task pinned to each node."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    def probe() -> str | None:  # nested: Ray ships it by value, so it runs without derbench
        try:
            import derbench
        except ImportError:
            return None
        return str(derbench.__version__)

    task = ray.remote(num_cpus=0)(probe)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    refs = [
        task.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
        ).remote()
        for n in nodes
    ]
    return {n["NodeManagerAddress"]: v for n, v in zip(nodes, ray.get(refs, timeout=120))}


def _check_nodes() -> dict[str, str]:
    import derbench

    versions = node_versions()
    missing = sorted(ip for ip, v in versions.items() if v is None)
    if missing:
        raise DerbenchError(
            f"derbench is not installed on Ray node(s) {', '.join(missing)}: install it there "
            f"(the same version, {derbench.__version__}) with {_EXTRA}"
        )
    other = sorted(f"{ip} ({v})" for ip, v in versions.items() if v != derbench.__version__)
    if other:
        raise DerbenchError(
            f"Ray node(s) {', '.join(other)} run another derbench than this one "
            f"({derbench.__version__})"
        )
    return {ip: str(v) for ip, v in versions.items()}


def connect(settings: RaySettings) -> Cluster:
    """Join or start the cluster of ``settings`` and check it can host the workers.

    A Ray connection the caller already made (``ray.is_initialized()``) is used as it is and
    left open. Raises :class:`DerbenchError` before any work when Ray is missing or of another
    version, the address does not answer, the cluster has fewer CPUs than ``workers *
    worker_cpus``, or a node lacks derbench.
    """
    if settings.workers is None:
        raise ValueError("connect() needs settings.workers (see derbench.algos.run.resolve_workers)")
    ray = require_ray()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    owned = False
    if not ray.is_initialized():
        if settings.local:
            need = math.ceil(settings.workers * settings.worker_cpus)
            ray.init(
                address="local", _node_ip_address=LOOPBACK_HEAD,
                num_cpus=max(os.cpu_count() or 1, need), include_dashboard=False,
                log_to_driver=False,
            )
        else:
            _reachable(settings.address)
            ray.init(address=settings.address, log_to_driver=False)
        owned = True
    cluster = Cluster(settings=settings, owned=owned)
    try:
        cpus = float(ray.cluster_resources().get("CPU", 0.0))
        need = settings.workers * settings.worker_cpus
        if need > cpus:
            raise DerbenchError(
                f"{settings.workers} workers of {settings.worker_cpus:g} CPU need {need:g} CPUs; "
                f"the cluster has {cpus:g} (lower --workers, or add nodes)"
            )
        cluster.nodes = _check_nodes()
    except BaseException:
        cluster.close()
        raise
    return cluster
