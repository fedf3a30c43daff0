"""One call scores any agent on a task: :func:`score` (``derbench score`` on the command line).

    import derbench.protocol
    card = derbench.protocol.score("ieee37-imbalance-v1", "runs/my_run", out="card.json")
    card["score"]["iqm"], card["score"]["ci"]

It loads the task's split (hash-checked), runs no defence and every run's agent on its
episodes on the reference engine (``opendss`` unless told otherwise), and returns the
scorecard (:mod:`derbench.protocol.scorecard`), written to ``out`` when given.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.protocol.agents import Agent, as_agent
from derbench.protocol.runner import run_split, run_splits
from derbench.protocol.scorecard import (
    FORMAT,
    SCHEMA_VERSION,
    feeder_files,
    hardware,
    package_version,
    save_scorecard,
    seal,
    validate,
)
from derbench.protocol.scoring import episode_bootstrap_ci, kpis, score_from_values
from derbench.protocol.splits import load_split
from derbench.protocol.stats import iqm, stratified_bootstrap_ci
from derbench.protocol.tasks import get_task

__all__ = ["REFERENCE_ENGINE", "score"]

REFERENCE_ENGINE = "opendss"
"""The engine scores are computed on by default, so rows stay comparable whatever trained them."""
METRIC = {
    "oscillation": "1 - sum_e int vo_worst dt (policy) / the same for no defence, over the scoring window, floor -1",
    "imbalance": "1 - sum_e int max(vi_worst - 0.01, 0) dt (policy) / the same for no defence, over the "
                 "scoring window, floor -1",
}


_BASELINES: dict[str, dict] = {}
"""No defence's episodes per (split, engine, device, overrides) in this process: scoring
several agents on one split simulates no defence once (it is deterministic)."""


def _baseline(sp, *, backend, device, overrides, log, folder=None, task=None) -> dict:
    key = {"split": sp.sha256, "entries": len(sp.entries), "engine": backend, "device": str(device),
           "overrides": overrides or {}}
    memo = json.dumps(key, sort_keys=True)
    result = _BASELINES.get(memo)
    if folder is None:
        if result is None:
            result = _BASELINES[memo] = run_split(None, sp, backend=backend, device=device,
                                                  overrides=overrides, log=log)
        return result
    from derbench.envs.engine import resolve
    from derbench.files import atomic_write

    # kept between processes: also keyed by the code and the feeder data
    key = {**key, "engine": resolve(backend, device), "derbench_version": package_version(),
           "feeder_files": feeder_files(task.feeder, task.env.get("regulator"))}
    name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    path = Path(folder) / f"none_{task.id}_{name}.json"
    simulated = False
    if result is None:
        result = _kept_baseline(path, key, log)
        if result is None:  # none yet, or unreadable: simulated, and the file written over
            result, simulated = run_split(None, sp, backend=backend, device=device, overrides=overrides,
                                          log=log), True
    _BASELINES[memo] = result
    if simulated or not path.is_file():
        # NaN kept as NaN (an attack-free episode's attack-window KPIs): a cache, not a record
        atomic_write(path, lambda f: json.dump({"key": key, "result": result}, f))
    return result


def _kept_baseline(path: Path, key: dict, log) -> dict | None:
    """No defence's episodes in ``path`` when it holds ``key``'s; None when it holds none."""
    try:
        saved = json.loads(path.read_text())
        if saved["key"] != key:
            return None
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if log is not None:
        log(f"no defence's episodes from {path}")
    return saved["result"]


def score(
    task: str,
    policy,
    *,
    split: str = "test",
    backend: str = REFERENCE_ENGINE,
    episodes: int | None = None,
    out: str | os.PathLike | None = None,
    device: str = "cpu",
    bootstrap_seed: int = 0,
    reps: int = 2000,
    overrides: dict | None = None,
    baselines: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Score ``policy`` (a SPEC string, an :class:`Agent` or a callable; a list of them: one
    per run, e.g. seeds) on ``task``'s ``split``; returns the sealed scorecard.

    ``episodes``: only the split's first N entries (a smoke run; the card says so).
    ``overrides``: env fields on every entry (tests only; the card records them and marks the
    score as not a protocol score). ``baselines``: a folder (a board's) where no defence's
    episodes are kept for the next process, keyed by split, engine, package version and the
    feeder's data files: no defence is deterministic, and on IEEE 8500 it costs minutes."""
    t = get_task(task)
    full = load_split(t, split)
    sp = full.head(episodes)
    if out is not None:
        from derbench.files import check_writable

        check_writable(out)
    runs = list(policy) if isinstance(policy, list | tuple) else [policy]
    if not runs:
        raise DerbenchError("no policy to score")
    from derbench.envs.config import EnvConfig

    action_max = EnvConfig.from_overrides(**t.env).action_max
    agents: list[Agent | None] = [as_agent(p, task=t.task, action_max=action_max) for p in runs]
    for agent in agents:
        if agent is not None:
            agent.probe()  # a wrong action shape: one line before any simulation
    t0 = time.perf_counter()
    say = log or (lambda _m: None)
    say(f"{t.id} {sp.name}: {len(sp.entries)} episodes, no defence")
    base = _baseline(sp, backend=backend, device=device, overrides=overrides, log=log, folder=baselines, task=t)
    say(f"{len(agents)} run(s): {', '.join(a.name if a else 'none' for a in agents)}")
    live = [a for a in agents if a is not None]  # no defence's runs reuse its baseline
    ran_live = iter(run_splits(live, sp, backend=backend, device=device, overrides=overrides, log=log)
                    if live else [])
    results, values = [], []
    for agent in agents:
        ran = next(ran_live) if agent is not None else base
        results.append(score_from_values(ran["episodes"], base["episodes"]))
        values.append(ran["episodes"])
    run_scores = [r["score"] for r in results]
    ci = list(stratified_bootstrap_ci(run_scores, iqm, reps=reps, seed=bootstrap_seed)) if len(runs) > 1 else None
    per_episode = [
        {"id": e["id"], "group": e["group"], "none": e["none"],
         "policy": [r["per_episode"][i]["policy"] for r in results]}
        for i, e in enumerate(results[0]["per_episode"])
    ]
    seeds = [e.scenario.seed for e in sp.entries]
    protocol = len(sp.entries) == len(full.entries) and not overrides and base["engine"] == REFERENCE_ENGINE
    card = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "derbench_version": package_version(),
        "created": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "protocol_score": protocol,
        "task": {"id": t.id, "feeder": t.feeder, "attack": t.task, "version": t.version, "env": t.env},
        "split": {"name": sp.name, "file": sp.file, "sha256": sp.sha256, "episodes": len(sp.entries),
                  "complete": len(sp.entries) == len(full.entries)},
        "env_overrides": dict(overrides or {}),
        "window": base["windows"],
        "engine": base["engine"],
        "hardware": hardware(),
        "feeder_files": feeder_files(t.feeder, t.env.get("regulator")),
        "seeds": {"env_seed": 0, "scenario_seeds_sha256": hashlib.sha256(json.dumps(seeds).encode()).hexdigest(),
                  "scenario_seeds": [min(seeds), max(seeds)], "bootstrap": bootstrap_seed, "reps": reps},
        "agents": [a.description if a is not None else {"spec": "none", "kind": "none"} for a in agents],
        "score": {
            "metric": METRIC[t.task],
            "runs": run_scores,
            "iqm": iqm(run_scores),
            "ci": ci,
            "episode_ci": [episode_bootstrap_ci([p["policy"] for p in r["per_episode"]],
                                                [p["none"] for p in r["per_episode"]],
                                                reps=reps, seed=bootstrap_seed) for r in results],
            "failed": [r["failed"] for r in results],
            "per_episode": per_episode,
        },
        "kpis": {"runs": [kpis(v, base["episodes"]) for v in values], "none": kpis(base["episodes"])},
        "wall_s": time.perf_counter() - t0,
    }
    card = seal(card)
    validate(card)
    if out is not None:
        save_scorecard(card, out)
    return card

