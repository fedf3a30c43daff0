"""The ray_local fixture: a private one-node cluster in the test process, on 127.0.0.2."""

import pytest

ray = pytest.importorskip("ray")


def test_the_private_cluster_stays_on_loopback(ray_local):
    assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.2"]
    assert ray.cluster_resources()["CPU"] == 2

    @ray.remote
    def where() -> str:
        return ray.util.get_node_ip_address()

    assert ray.get(where.remote(), timeout=60) == "127.0.0.2"
