"""Ray fixtures: a private one-process cluster and a real two-node cluster, both on loopback."""

import contextlib
import secrets
import shutil
import tempfile

import pytest

from derbench.cluster.loopback import HEAD_IP, LoopbackCluster


@contextlib.contextmanager
def driver_env(ray, env: dict[str, str]):
    """`env` in os.environ, and Ray's cached auth token dropped, for a ray.init in this process."""
    if ray.is_initialized():
        ray.shutdown()
    from ray._raylet import AuthenticationTokenLoader

    # Ray caches the first token a process loads (or that it found none): without a reset, a
    # ray.init after one with another token (an earlier fixture, test, ...) is refused.
    with pytest.MonkeyPatch.context() as mp:
        for name, value in env.items():
            mp.setenv(name, value)
        mp.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
        AuthenticationTokenLoader.instance().reset_cache()
        try:
            yield
        finally:
            ray.shutdown()
    AuthenticationTokenLoader.instance().reset_cache()


@pytest.fixture(scope="module")
def ray_local():
    """ray.init of a private local cluster (2 CPUs, one node on 127.0.0.2) in this process."""
    ray = pytest.importorskip("ray")
    # A token of its own: without one, ray.init would write one to ~/.ray/auth_token.
    env = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32),
           "RAY_USAGE_STATS_ENABLED": "0"}  # fmt: skip
    temp_dir = tempfile.mkdtemp(prefix="lbray-", dir="/tmp")  # not /tmp/ray, shared by all
    try:
        with driver_env(ray, env):
            ray.init(address="local", _node_ip_address=HEAD_IP, num_cpus=2,
                     include_dashboard=False, _temp_dir=temp_dir)  # fmt: skip
            yield ray
    finally:
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def ray_two_nodes():
    """A LoopbackCluster of two nodes, with this process connected to it as a driver."""
    ray = pytest.importorskip("ray")
    with LoopbackCluster(nodes=2) as cluster, driver_env(ray, cluster.env):
        ray.init(address=cluster.address)
        yield cluster
