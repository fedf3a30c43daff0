"""LoopbackCluster: a real two-node Ray cluster on 127.0.0.2 and 127.0.0.3 that stops cleanly."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from derbench.cluster.loopback import LoopbackCluster

ray = pytest.importorskip("ray")


def answers(address: str) -> bool:
    host, port = address.split(":")
    try:
        socket.create_connection((host, int(port)), timeout=1).close()
        return True
    except OSError:
        return False


def node_ips_of_pinned_tasks() -> dict[str, str]:
    """{node IP known to the GCS: IP reported by a task pinned to that node}, for every node."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    @ray.remote(num_cpus=1)
    def where() -> str:
        return ray.util.get_node_ip_address()

    nodes = [n for n in ray.nodes() if n["Alive"]]
    refs = [where.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote()
            for n in nodes]  # fmt: skip
    return dict(zip([n["NodeManagerAddress"] for n in nodes], ray.get(refs, timeout=60)))


@pytest.mark.slow  # the two-node cluster costs ~15 s to start; Ray on one node: test_ars_ray
def test_two_nodes_alive_on_loopback(ray_two_nodes):
    assert ray_two_nodes.node_ips == ["127.0.0.2", "127.0.0.3"]
    assert ray_two_nodes.address.startswith("127.0.0.2:")
    alive = sorted(n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"])
    assert alive == ["127.0.0.2", "127.0.0.3"]
    assert ray.cluster_resources()["CPU"] == 2
    assert ray.util.get_node_ip_address() == "127.0.0.2"  # the driver, too, stays on loopback


@pytest.mark.slow  # the two-node cluster costs ~15 s to start; Ray on one node: test_ars_ray
def test_a_task_runs_on_each_node(ray_two_nodes):
    assert node_ips_of_pinned_tasks() == {"127.0.0.2": "127.0.0.2", "127.0.0.3": "127.0.0.3"}


@pytest.mark.slow  # the two-node cluster costs ~15 s to start; Ray on one node: test_ars_ray
def test_a_driver_without_the_clusters_token_is_refused(ray_two_nodes):
    env = {**os.environ, **ray_two_nodes.env, "RAY_AUTH_TOKEN": "0" * 64}
    run = subprocess.run([sys.executable, "-c", "import ray, sys; ray.init(address=sys.argv[1])",
                          ray_two_nodes.address], env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode != 0
    assert "AuthenticationError" in run.stderr


@pytest.mark.slow  # the two-node cluster costs ~15 s to start; Ray on one node: test_ars_ray
def test_stop_ends_all_of_its_cluster_and_nothing_else(ray_two_nodes):
    other = LoopbackCluster(nodes=2)
    try:
        other.start()
        assert other.address != ray_two_nodes.address and answers(other.address)
        assert len(other.pids()) >= 8  # 2 x (ray start, raylet, agents, ...) + the head's GCS
    finally:
        other.stop()
    assert other.pids() == []  # by session and by temp dir in /proc/*/cmdline
    assert not os.path.exists(other.temp_dir)
    assert not answers(other.address)
    # The fixture's cluster, started separately, still has both nodes and runs on both.
    assert ray_two_nodes.pids() and answers(ray_two_nodes.address)
    assert node_ips_of_pinned_tasks() == {"127.0.0.2": "127.0.0.2", "127.0.0.3": "127.0.0.3"}


def test_a_start_that_times_out_says_why_and_leaves_nothing():
    cluster = LoopbackCluster(nodes=2, timeout_s=1)
    with pytest.raises(TimeoutError, match=r"(?s)timed out after 1 s.*node0\.log"):
        cluster.start()
    assert cluster.pids() == []
    assert not answers(cluster.address)


@pytest.mark.slow
def test_nodes_end_when_the_process_that_started_them_is_killed():
    code = ("import sys; from derbench.cluster.loopback import LoopbackCluster;"
            "c = LoopbackCluster(nodes=2).start(); print(c.address, flush=True); sys.stdin.read()")  # fmt: skip
    owner = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        address = owner.stdout.readline().strip()
        assert answers(address)
        owner.send_signal(signal.SIGKILL)  # no stop(), no atexit
        owner.wait()
        for _ in range(300):
            if not answers(address):
                break
            time.sleep(0.1)
        assert not answers(address)
    finally:
        owner.kill()


@pytest.mark.slow  # ~20 s quiet; worker-count independence on one node: test_ars_ray
def test_a_short_ars_run_on_two_nodes_is_the_local_run(ray_two_nodes, tmp_path):
    """Adam-ARS with one worker per node (1 CPU each) gives the local run's files bit for bit."""
    from cluster._runs import results, same, tiny
    from derbench.algos.run import train
    from derbench.cluster import RaySettings

    cfg = tiny("oscillation")
    train(cfg, out_dir=tmp_path / "local", progress=False)
    train(cfg, out_dir=tmp_path / "two", progress=False,
          ray=RaySettings(address=ray_two_nodes.address, workers=2))
    assert same(results(tmp_path / "two"), results(tmp_path / "local"))
