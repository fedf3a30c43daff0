"""Every size a run takes has a bound: the static limits, and a memory estimate checked before
any work (docs/limits.md).

The limits are far above any run of the paper (8 directions, 100 epochs, 8 episodes) and far
below what hangs a machine: ``directions = 10**9`` used to build 2e9 OpenDSS circuits, one
after another, silently. The configs' ``RANGES`` (:mod:`derbench.algos.trainconfig`,
:mod:`derbench.envs.config`) and the command line's integer options take them from here; a
size inside them can still be too big for this machine's memory, which :func:`check_memory`
tells from :func:`env_bytes` before a folder is made. It imports nothing of derbench but
its error type (the configs and the command line import it).
"""

from __future__ import annotations

import os

from derbench.errors import DerbenchError

__all__ = [
    "DIRECTIONS_MAX", "EPISODE_S_MAX", "EPISODES_MAX", "EPOCHS_MAX", "HIDDEN_MAX", "ITERATIONS_MAX",
    "LAYERS_MAX", "MINIBATCH_MAX", "REPS_MAX", "ROWS_MAX", "SCENARIOS_PER_DIRECTION_MAX",
    "SEEDS_MAX", "THREADS_MAX", "UPDATE_EPOCHS_MAX", "available_bytes", "check_memory", "env_bytes", "row_bytes",
]

EPOCHS_MAX = 100_000
"""training epochs (--epochs, epochs, eval_every, checkpoint_every)"""
DIRECTIONS_MAX = 4_096
"""ARS directions N per iteration"""
SCENARIOS_PER_DIRECTION_MAX = 64
"""ARS scenarios S per +/- pair"""
ROWS_MAX = 100_000
"""rows of one env (episodes run as one batch): ARS's 2 N S, PPO's episodes_per_epoch,
eval_episodes, ``evaluate --episodes``"""
EPISODES_MAX = ROWS_MAX
"""episodes of one evaluation, run as one batch"""
UPDATE_EPOCHS_MAX = 1_000
"""PPO's passes over an epoch's data"""
MINIBATCH_MAX = 1_000_000
"""PPO's transitions per gradient step"""
HIDDEN_MAX = 4_096
"""units of one hidden layer"""
LAYERS_MAX = 16
"""hidden layers of a policy or critic"""
EPISODE_S_MAX = 86_400
"""simulated seconds of an episode, and of its warm-up (a day; the paper's episode is 700 s)"""
ITERATIONS_MAX = 10_000
"""power-flow iterations per solve (max_iterations)"""
REPS_MAX = 1_000_000
"""bootstrap replications of ``derbench score``"""
SEEDS_MAX = 1_000
"""seeds per algorithm and task of ``derbench leaderboard``"""
THREADS_MAX = 1_024
"""torch intra-op threads"""

# Resident memory one env row adds (MiB): measured on ieee13/37/123 (32 rows after a reset and
# a step; opendss 2.2 / 2.7 / 4.6, torch 0.04 / 0.43 / 1.9, compiled 0.14 / 0.21 / 0.03) and
# rounded up. ieee8500's in whole episodes: opendss measured in a 36-row scoring env (18.8 GB
# RSS, ~500 MiB a row), compiled in a 108-row search batch (5.85 GB RSS, ~36 MiB a row; before
# the rollout stopped holding every second's node voltages, ~100); torch's there is not
# measured and taken as compiled's. A manifest not listed here is estimated from its inverter
# count at ieee8500's per-inverter rate.
_ROW_MIB = {
    "opendss": {"ieee13": 2.5, "ieee37": 3.0, "ieee123": 5.0, "ieee8500": 500.0},
    "torch": {"ieee13": 0.5, "ieee37": 0.5, "ieee123": 2.0, "ieee8500": 40.0},
    "compiled": {"ieee13": 0.5, "ieee37": 0.5, "ieee123": 0.5, "ieee8500": 40.0},
}
_IEEE8500_INVERTERS = 1177
_BASE_MIB = 1024  # the interpreter, torch, the compiled feeder and its kernels
_HEADROOM = 0.8  # of the available memory a run may plan to use


def row_bytes(feeder: str, engine: str, inverters: int | None = None) -> int:
    """Estimated bytes one env row of ``feeder`` on ``engine`` holds."""
    table = _ROW_MIB.get(engine, _ROW_MIB["opendss"])
    if feeder in table:
        mib = table[feeder]
    else:
        share = (inverters or _IEEE8500_INVERTERS) / _IEEE8500_INVERTERS
        mib = max(table["ieee13"], table["ieee8500"] * share)
    return int(mib * 2**20)


def env_bytes(feeder: str, engine: str, rows: int, inverters: int | None = None) -> int:
    """Estimated bytes of a process running envs of ``rows`` rows in all."""
    return _BASE_MIB * 2**20 + rows * row_bytes(feeder, engine, inverters)


def available_bytes() -> int | None:
    """Memory this process may still take: MemAvailable, or less under a cgroup limit; None
    where neither can be read."""
    found = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    found.append(int(line.split()[1]) * 1024)
    except OSError:
        pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current") as f:
            used = int(f.read())
        if limit != "max":
            found.append(max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return min(found) if found else None


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB"


def check_memory(what: str, feeder: str, engine: str, rows: int, *,
                 inverters: int | None = None, available: int | None = None) -> int:
    """The estimate of :func:`env_bytes`; DerbenchError (one line: the estimate, the memory there
    is) when it exceeds the share of ``available`` (default: :func:`available_bytes`) a run
    may plan on. ``$DERBENCH_MEMORY_CHECK=0`` skips the refusal."""
    need = env_bytes(feeder, engine, rows, inverters)
    have = available_bytes() if available is None else available
    if have is None or os.environ.get("DERBENCH_MEMORY_CHECK", "1") == "0":
        return need
    if need > _HEADROOM * have:
        per_row = row_bytes(feeder, engine, inverters) / 2**20
        raise DerbenchError(
            f"{what} needs about {_gib(need)} ({rows} env rows x {per_row:g} MiB on {feeder} "
            f"with the {engine} engine, + {_gib(_BASE_MIB * 2**20)}), more than "
            f"{int(_HEADROOM * 100)} % of the {_gib(have)} available here (docs/limits.md; "
            "DERBENCH_MEMORY_CHECK=0 skips this check)")
    return need
