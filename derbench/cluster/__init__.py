"""Scale-out on Ray (the optional extra ``derbench[ray]``).

* :mod:`~derbench.cluster.connect`: join or start a cluster, checked before any work;
* :mod:`~derbench.cluster.population`: ARS's population rollout split over ``K`` actors,
  bitwise the same as in one process;
* :mod:`~derbench.cluster.ppo`: PPO's collection by TorchRL's ``RayCollector``;
* :mod:`~derbench.cluster.loopback`: a multi-node cluster on loopback addresses (tests,
  benchmarks).

Nothing here imports Ray at import time: without the extra, derbench works on one machine
and every Ray option fails with one message naming the extra.
"""

from derbench.cluster.connect import Cluster, RaySettings, connect, require_ray

__all__ = ["Cluster", "RaySettings", "connect", "require_ray"]
