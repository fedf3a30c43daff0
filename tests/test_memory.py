"""Building and dropping envs keeps memory flat on every engine (issue 26): each env's OpenDSS
contexts (the OpenDSS engine's, and the one the torch and compiled engines read Y from) are
freed, and RSS grows by at most 1 MiB per env once the allocator is warm.

Before the fix DSS-Python's context maps kept every context: ~9 MiB per OpenDSS env, ~1.6 MiB
per torch or compiled env on IEEE 13 (benchmarks/memory.py measures the full table).
"""

from __future__ import annotations

import gc
import os

import pytest

import derbench
from derbench.envs.engine import ENGINES, compiled_available

MIB_PER_ENV = 1.0
ALLOCATOR_NOISE_MIB = 6.0


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _live_contexts() -> int:
    from dss._cffi_api_util import CffiApiUtil

    return len(CffiApiUtil._ctx_to_util)


def _build_and_drop(engine: str, batch: int = 2) -> None:
    env = derbench.make_env(feeder="ieee13", task="imbalance", batch_size=(batch,), seed=0,
                            backend=engine, episode_s=60)
    env.rand_step(env.reset())  # the power flow has solved
    if engine == "opendss":
        assert len(env.sim.backend._contexts) == batch  # (one context per row to free)
    del env
    gc.collect()


def _growth_per_env(engine: str, warm: int, builds: int) -> tuple[float, list[float]]:
    for _ in range(warm):
        _build_and_drop(engine)
    rss = [_rss_mib()]
    for _ in range(builds):
        _build_and_drop(engine)
        rss.append(_rss_mib())
    return (rss[-1] - rss[0]) / builds, rss


def _engine(name: str) -> str:
    if name == "compiled" and not compiled_available()[0]:
        pytest.skip(f"the compiled engine is not available: {compiled_available()[1]}")
    return name


@pytest.mark.parametrize("engine", ENGINES)
def test_dropped_envs_free_their_dss_contexts_and_rss_stays_flat(engine):
    engine = _engine(engine)
    _build_and_drop(engine)  # the feeder compiled, kernels loaded, caches filled
    before = _live_contexts()
    builds = 3
    per_env, rss = _growth_per_env(engine, warm=1, builds=builds)
    assert _live_contexts() == before  # none kept (each build made 1 or 2): the leak's cause
    # Over 3 builds RSS also swings by the allocator's few MiB (measured up to 6), so the
    # 1 MiB per env bar is the slow test's, over 41 builds; here a leak of whole envs fails.
    assert rss[-1] - rss[0] <= builds * MIB_PER_ENV + ALLOCATOR_NOISE_MIB, f"{engine}: RSS {rss} MiB"


@pytest.mark.slow
@pytest.mark.parametrize("engine", ENGINES)
def test_rss_grows_at_most_1_mib_per_env_over_builds_10_to_50(engine):
    engine = _engine(engine)
    per_env, rss = _growth_per_env(engine, warm=9, builds=41)  # builds 10..50
    assert per_env <= MIB_PER_ENV, f"{engine}: RSS {rss[0]:.0f} -> {rss[-1]:.0f} MiB, {per_env:.2f} MiB per env"


def test_a_context_is_freed_when_its_owner_goes_without_close():
    from derbench.grid.dsscontext import owned_context

    class Owner:
        pass

    owner = Owner()
    before = _live_contexts()
    ctx, free = owned_context(owner)
    ctx.Text.Command("clear")
    assert _live_contexts() == before + 1 and free.alive
    del ctx, owner
    gc.collect()
    assert _live_contexts() == before and not free.alive
