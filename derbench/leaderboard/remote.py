"""The leaderboard's cells as Ray tasks (``derbench leaderboard --ray``), at most ``K`` at a time.

A cell is self-contained (its config and its run folder): a task makes the local loop's very
call, :func:`~derbench.leaderboard.cells.train_and_evaluate`, with the driver's torch threads,
so its record is the local one. The run folders are the only state, so resuming works as
locally: a finished cell's ``record.json`` is reused, an interrupted one resumes.

* **Shared folder.** Every node writes its cells under ``--out`` at the same path, so that
  folder must be on a filesystem all nodes mount there, with ``flock`` working across them
  (the run-folder locks). :func:`check_out_folder` probes every node before a cell is sent.
* **Faults.** Ray re-runs a task whose worker process died (:data:`RETRIES`). The new attempt
  resumes the cell from its last checkpoint and takes over the lock the dead worker left when
  that worker was on its own host (:func:`~derbench.rundir.left_by_dead_process`). A lock left
  on another host cannot be checked from here: that attempt fails with the lock's message and
  the leaderboard stops; once that run is known to be over, re-run with ``--force``.
* **Interrupts.** On an error or Ctrl-C the running tasks are cancelled (a KeyboardInterrupt in
  each, so they release their folders) before the driver lets the cluster go.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from derbench.errors import DerbenchError, quoted
from derbench.files import write_text_atomic
from derbench.leaderboard.cells import train_and_evaluate
from derbench.leaderboard.records import RunRecord
from derbench.rundir import RunFolderLock, left_by_dead_process

__all__ = ["RETRIES", "check_out_folder", "default_workers", "run_cells"]

#: Re-runs of a cell whose worker process died, before the leaderboard fails.
RETRIES = 3
#: How long cancelled tasks get to unwind (release their locks) before the driver goes on.
_CANCEL_WAIT_S = 60.0


def default_workers(cells: int) -> int:
    """``K`` without ``--workers``: this machine's CPU count, at most the number of cells."""
    return max(1, min(os.cpu_count() or 1, cells))


def run_cell(cfg, run_dir: str, eval_seed: int, progress: bool, force: bool, threads: int) -> RunRecord:
    """One cell on a Ray worker: the local loop's call, in the driver's torch threads."""
    torch.set_num_threads(threads)
    # a lock left by a dead worker of this host (Ray re-ran the task) is ours to take over
    with RunFolderLock(folder=run_dir, force=force or left_by_dead_process(run_dir)):
        return train_and_evaluate(cfg, out_dir=run_dir, eval_seed=eval_seed, progress=progress,
                                  force=force)


def run_cells(
    cells: Sequence[tuple[object, Path]],
    *,
    workers: int,
    worker_cpus: float = 1.0,
    eval_seed: int,
    progress: bool = False,
    force: bool = False,
    on_done: Callable[[RunRecord], None] | None = None,
) -> list[RunRecord]:
    """Train and evaluate ``cells`` (``(config, run folder)`` pairs, absolute folders) as Ray
    tasks, ``workers`` at a time; the records in the order of ``cells``. ``on_done`` is
    called with each record as it arrives. The first failing cell's error is raised."""
    import ray

    task = ray.remote(num_cpus=worker_cpus, max_retries=RETRIES)(run_cell)
    threads = torch.get_num_threads()
    records: list[RunRecord | None] = [None] * len(cells)
    running: dict = {}  # ObjectRef -> cell index
    todo = iter(enumerate(cells))
    try:
        while True:
            while len(running) < workers and (nxt := next(todo, None)) is not None:
                i, (cfg, run_dir) = nxt
                running[task.remote(cfg, str(run_dir), eval_seed, progress, force, threads)] = i
            if not running:
                break
            [ref], _ = ray.wait(list(running), num_returns=1)
            i = running.pop(ref)
            records[i] = _result(ray, ref, cells[i][1])
            if on_done is not None:
                on_done(records[i])
    except BaseException:
        _cancel(ray, list(running))
        raise
    return records  # type: ignore[return-value]


def _result(ray, ref, run_dir: Path) -> RunRecord:
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:  # the cell's own error, as the local loop raises it
        if isinstance(err.cause, Exception):
            raise err.cause from None
        raise
    except ray.exceptions.RayError as err:  # its worker died RETRIES + 1 times, or its node
        raise DerbenchError(f"{run_dir.name}: the Ray task failed ({type(err).__name__}: "
                            f"{quoted(err)})") from err


def _cancel(ray, refs: list) -> None:
    for ref in refs:
        ray.cancel(ref)  # KeyboardInterrupt in the task: it unwinds and releases its folder
    if refs:
        ray.wait(refs, num_returns=len(refs), timeout=_CANCEL_WAIT_S)


# ------------------------------------------------------------------ the shared --out folder
def _probe(path: str, token: str) -> str | None:
    """On a node: None when ``path`` holds ``token`` and its folder is writable, else why not."""
    try:
        seen = Path(path).read_text()
    except OSError as err:
        return f"cannot read {path}: {err.strerror or err}"
    if seen != token:
        return f"{path} holds another probe: not the same folder"
    try:
        write_text_atomic(Path(path).with_suffix(f".{uuid.uuid4().hex}"), token).unlink()
    except OSError as err:
        return f"cannot write there: {err.strerror or err}"
    return None


def check_out_folder(out_dir: Path, worker_cpus: float = 1.0) -> dict[str, str | None]:
    """Check that every node able to run a cell sees ``out_dir`` (absolute) as this machine
    does and can write there: a file written here is read back on each node. Returns ``{node
    ip: None}``; raises DerbenchError naming the nodes that do not."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    token = uuid.uuid4().hex
    path = write_text_atomic(out_dir / f".derbench-probe-{token}", token)
    nodes = [n for n in ray.nodes()
             if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) >= worker_cpus]
    if not nodes:
        raise DerbenchError(f"no Ray node has the {worker_cpus:g} CPUs a cell needs (lower --worker-cpus)")
    probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
    try:
        refs = [probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                .remote(str(path), token) for n in nodes]
        found = {n["NodeManagerAddress"]: why for n, why in zip(nodes, ray.get(refs, timeout=120))}
    finally:
        path.unlink(missing_ok=True)
    bad = [f"{ip} ({why})" for ip, why in sorted(found.items()) if why]
    if bad:
        raise DerbenchError(
            f"--out {out_dir} is not shared with Ray node(s) {'; '.join(bad)}: every node writes "
            "its cells there, so put it on a filesystem all nodes mount at that same path"
        )
    return found
