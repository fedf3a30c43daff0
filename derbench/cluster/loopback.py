"""A real multi-node Ray cluster on loopback addresses of this one machine (Linux), for tests.

The head is 127.0.0.2 and node i is 127.0.0.(2+i): Ray rewrites 127.0.0.1 and localhost to
the machine's interface address, which tests must never reach. Each node is one
``ray start --block`` in a session of its own, so stop() ends exactly this cluster's
processes and never another Ray on the machine (``ray stop`` would end them all).
Ray runs in subprocesses only: this module imports nothing of it.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HEAD_IP = "127.0.0.2"

# Execs the rest of its command line (a `ray start`) with SIGTERM as its parent-death signal
# (PR_SET_PDEATHSIG = 1), so a test run that is killed leaves no Ray node behind.
_WITH_DEATH_SIGNAL = (
    "import ctypes, os, signal, sys; ctypes.CDLL(None).prctl(1, signal.SIGTERM);"
    " os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
)
# A throwaway driver: exits 0 once every node IP given is alive in the cluster.
_WAIT_FOR_NODES = """
import sys, time, ray
ray.init(address=sys.argv[1], logging_level="ERROR", log_to_driver=False)
want = set(sys.argv[2:])
while not want <= {n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]}:
    time.sleep(0.2)
"""


def _free_port() -> int:
    # Free on every interface: the GCS and the raylets listen on all of them.
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _processes(sessions: set[int], marker: str) -> list[int]:
    """Live processes in one of `sessions` or with `marker` in their command line."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:  # it ended meanwhile
            continue
        state, _ppid, _pgrp, session = stat.rsplit(")", 1)[1].split()[:4]
        if state != "Z" and (int(session) in sessions or marker in cmdline):
            found.append(int(entry.name))
    return found


class LoopbackCluster:
    """`nodes` Ray nodes on 127.0.0.2, 127.0.0.3, ...; a context manager.

    `address` is the head's GCS address for ``ray.init(address=...)``, and `env` the
    variables that a driver, or any process talking to the cluster, needs set. The nodes
    also end when the thread that called start() ends (see _WITH_DEATH_SIGNAL).
    """

    def __init__(self, *, nodes: int = 2, cpus_per_node: float = 1,
                 object_store_mb: int = 150, timeout_s: float = 120.0):  # fmt: skip
        if not 1 <= nodes <= 250:
            raise ValueError(f"nodes must be 1..250 (127.0.0.2..127.0.0.251), not {nodes}")
        if object_store_mb < 75:  # Ray's minimum; fail here rather than after the head's GCS
            raise ValueError(f"object_store_mb must be at least 75, not {object_store_mb}")
        if not float(cpus_per_node).is_integer():  # ray start --num-cpus takes integers
            raise ValueError(f"cpus_per_node must be a whole number, not {cpus_per_node}")
        self.node_ips = [f"127.0.0.{2 + i}" for i in range(nodes)]
        self.cpus_per_node = int(cpus_per_node)
        self.object_store_mb = object_store_mb
        self.timeout_s = timeout_s
        # A fresh token per cluster, in the environment: in token mode `ray start --head`
        # refuses to start without one, and Ray's default ~/.ray/auth_token is the user's.
        self.env = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32),
                    "RAY_USAGE_STATS_ENABLED": "0"}  # fmt: skip
        self.port: int | None = None
        self.temp_dir: str | None = None  # kept after stop(), which removes the directory
        self._procs: list[subprocess.Popen] = []  # the nodes' `ray start`s, head first
        self._sessions: set[int] = set()  # their session ids (= their pids)

    @property
    def address(self) -> str:
        if self.port is None:
            raise RuntimeError("LoopbackCluster is not started")
        return f"{HEAD_IP}:{self.port}"

    def start(self) -> LoopbackCluster:
        """Start every node; return once all of them are alive in the cluster."""
        if self._procs:
            raise RuntimeError("LoopbackCluster is already started")
        self._sessions = set()
        # Short: Ray's Unix socket paths inside it must stay under 107 characters.
        self.temp_dir = tempfile.mkdtemp(prefix="lbray-", dir="/tmp")
        self.port = _free_port()
        # No drain wait on SIGTERM (30 s by default): nothing here needs draining.
        env = {**os.environ, **self.env, "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}
        deadline = time.monotonic() + self.timeout_s
        try:
            # The client server's default port (10001) is fixed: a second cluster would clash.
            self._launch(0, ["--head", "--port", str(self.port), "--include-dashboard", "false",
                             "--ray-client-server-port", str(_free_port())], env)  # fmt: skip
            self._wait(deadline, "the head's GCS port to open", self._gcs_answers)
            for i in range(1, len(self.node_ips)):
                self._launch(i, ["--address", self.address], env)
            self._wait_for_nodes(deadline, env)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """End every process of this cluster, and only those; safe to call twice."""
        procs, self._procs = self._procs, []
        for proc in procs:  # each `ray start` alone: its SIGTERM handler ends its node
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 15
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        # Kill what is left: a node's processes keep its session after its `ray start`
        # ended, and the workers' retitled command lines (ray::IDLE) lack the temp dir.
        for _ in range(50):
            left = self.pids()
            if not left:
                break
            for pid in left:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.1)
        for proc in procs:
            proc.poll()  # reap
        if self.temp_dir is not None:
            shutil.rmtree(self.temp_dir, ignore_errors=True)

    def pids(self) -> list[int]:
        """The live processes of this cluster (of its last start(), once stopped)."""
        return _processes(self._sessions, self.temp_dir) if self.temp_dir else []

    def __enter__(self) -> LoopbackCluster:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _launch(self, i: int, args: list[str], env: dict[str, str]) -> None:
        cmd = [sys.executable, "-c", _WITH_DEATH_SIGNAL, "-m", "ray.scripts.scripts",
               "start", "--block", "--node-ip-address", self.node_ips[i],
               "--temp-dir", self.temp_dir, "--num-cpus", str(self.cpus_per_node),
               "--object-store-memory", str(self.object_store_mb * 2**20),
               # Its default port (52365) is fixed: a second node or cluster would clash.
               "--dashboard-agent-listen-port", str(_free_port()),
               "--disable-usage-stats", *args]  # fmt: skip
        self._procs.append(self._spawn(cmd, f"node{i}", env, new_session=True))
        self._sessions.add(self._procs[-1].pid)

    def _spawn(self, cmd: list[str], name: str, env, *, new_session: bool) -> subprocess.Popen:
        with open(Path(self.temp_dir) / f"{name}.log", "wb") as log:
            return subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=new_session)  # fmt: skip

    def _gcs_answers(self) -> bool:
        try:
            socket.create_connection((HEAD_IP, self.port), timeout=0.5).close()
            return True
        except OSError:
            return False

    def _wait_for_nodes(self, deadline: float, env: dict[str, str]) -> None:
        cmd = [sys.executable, "-c", _WAIT_FOR_NODES, self.address, *self.node_ips]
        waiter = None

        def all_alive() -> bool:
            nonlocal waiter
            if waiter is None or waiter.poll() not in (None, 0):  # again if it came too early
                waiter = self._spawn(cmd, "wait", env, new_session=False)
            return waiter.poll() == 0

        try:
            self._wait(deadline, "every node to be alive", all_alive)
        finally:
            if waiter is not None:
                waiter.kill()
                waiter.wait()

    def _wait(self, deadline: float, what: str, done) -> None:
        while not done():
            dead = [i for i, proc in enumerate(self._procs) if proc.poll() is not None]
            if dead or time.monotonic() > deadline:
                error = RuntimeError if dead else TimeoutError
                why = f"node {dead[0]} exited" if dead else f"timed out after {self.timeout_s} s"
                raise error(f"LoopbackCluster: {why} waiting for {what}\n{self._logs()}")
            time.sleep(0.1)

    def _logs(self, lines: int = 15) -> str:
        """The last `lines` lines of each node's (and the waiting driver's) output."""
        tails = []
        for log in sorted(Path(self.temp_dir).glob("*.log")):
            tail = log.read_text(errors="replace").splitlines()[-lines:]
            tails.append(f"--- {log.name}, last {len(tail)} lines:\n" + "\n".join(tail))
        return "\n".join(tails)
