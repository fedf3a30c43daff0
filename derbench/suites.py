"""Named evaluation suites: fixed batches of episodes outside the training distribution (issue 13).

    derbench evaluate --suite generalisation --feeder ieee37 --task oscillation --policy RUN

The suite ``generalisation`` has six members; each changes one thing of the training
feeder's evaluation set (the fixed 8 scenarios, :meth:`ScenarioSampler.evaluation_set`) and
keeps the rest of the policy's environment (the training config's env fields):

========  =====================================================================  ========
member    what differs from the evaluation set                                   episodes
========  =====================================================================  ========
shares    attack shares 5 / 12.5 / 27.5 / 42.5 %, off the training grid          8
          (10, 15, ..., 50 %), x the 2 evaluation windows
windows   the evaluation shares at the 2 held-out profile windows, which no      8
          training draw uses (``scenarios="heldout"``)
scaling   (load, PV) scaling (0.8, 1.2) and (1.2, 0.8), outside the training     2 x 4
          range (0.9, 1.1) of both; shares 20 / 40 % x 2 windows
rearm     the re-arming attacks (``rearm=True``, :mod:`derbench.der.attacks`)    8
start     the attack starts at 0.5x and 1.75x the training start (100 and 350 s  2 x 4
          of the 700 s episode at the default 200 s); shares 20 / 40 % x 2
          windows
feeders   the other feeders of ieee13 / ieee37 / ieee123 (all have the same      2 x 4
          9-dim observation and 3-dim action), each on its own default
          regulator; shares 20 / 40 % x 2 windows
========  =====================================================================  ========

Every part is :func:`derbench.evaluation.evaluate` with ``seed`` on a fixed scenario list
(``scenarios="eval"`` / ``"heldout"``, as many episodes as scenarios), so a member is a pure
function of (policy, training feeder, task, seed, backend, env fields): the seed draws only
the inverters' switching delays. A member's **cut** is ``100 (1 - policy / no defence)`` of
the task's metric (oscillation: the VO attack-window mean; imbalance: the VI attack-window
mean), each averaged over the member's episodes, with no defence run on the very same
episodes; the **suite score** is the mean of the members' cuts.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from derbench.envs.config import EnvConfig
from derbench.envs.engine import resolve
from derbench.errors import DerbenchError
from derbench.evaluation import evaluate, format_table, summarise

__all__ = [
    "FEEDERS",
    "MEMBERS",
    "METRIC",
    "OFF_GRID_SHARES",
    "SCALINGS",
    "START_FACTORS",
    "SUITE_NAMES",
    "Member",
    "Part",
    "compare",
    "cut_pct",
    "format_suite",
    "part_scenarios",
    "run_suite",
    "suite_members",
    "summaries",
]

SUITE_NAMES = ("generalisation",)
MEMBERS = ("shares", "windows", "scaling", "rearm", "start", "feeders")
"""The generalisation suite's members, in order."""
FEEDERS = ("ieee13", "ieee37", "ieee123")
"""The feeders of the 'feeders' member (each but the training feeder)."""
OFF_GRID_SHARES = (0.05, 0.125, 0.275, 0.425)
"""'shares': below the training grid's 10 % and halfway between its 5 % steps."""
SCALINGS = ((0.8, 1.2), (1.2, 0.8))
"""'scaling': (load, PV) pairs, outside the training range (0.9, 1.1) of both."""
START_FACTORS = (0.5, 1.75)
"""'start': attack start times as multiples of the training start (200 s -> 100, 350 s)."""
DEFAULT_STARTS = (100, 350)
"""'start' where the training attack starts at 0 s."""
PART_SHARES = (0.2, 0.4)
"""Shares of the members run in two parts (x 2 windows: 4 episodes per part)."""
METRIC = {"oscillation": "vo_attack_mean", "imbalance": "vi_attack_mean"}
"""The metric whose cut scores a member, per task."""


@dataclass(frozen=True)
class Part:
    """One batch of a member: ``evaluate(feeder=..., episodes=..., **overrides)``."""

    feeder: str
    episodes: int
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Member:
    name: str
    description: str
    parts: tuple[Part, ...]

    @property
    def episodes(self) -> int:
        return sum(p.episodes for p in self.parts)


def suite_members(name: str, *, feeder: str, task: str, env: dict | None = None) -> list[Member]:
    """The members of suite ``name`` for a policy trained on ``feeder`` / ``task`` with the env
    fields ``env`` (a training config's ``env_overrides()``; they apply to every part but
    where a member sets them; the 'feeders' member drops the training feeder's regulator)."""
    if name not in SUITE_NAMES:
        raise DerbenchError(f"unknown suite {name!r}; known suites: {', '.join(SUITE_NAMES)}")
    if task not in METRIC:
        raise DerbenchError(f"the {name} suite needs an attack task ({', '.join(METRIC)}), got {task!r}")
    base = {k: v for k, v in (env or {}).items() if k not in ("scenarios", "attack_share")}
    base.update(scenarios="eval", attack_share=None)
    cfg = EnvConfig.from_overrides(**{k: v for k, v in base.items() if k != "extra"})
    windows = 2  # every evaluation set: its shares x 2 profile windows

    def part(shares, *, on=feeder, drop=(), **over) -> Part:
        fields = {k: v for k, v in base.items() if k not in drop}
        return Part(on, len(shares) * windows, {**fields, "eval_shares": tuple(shares), **over})

    # a start past a (short, test) episode leaves its part without attack seconds: null metrics
    starts = [int(round(f * cfg.attack_start_s)) if cfg.attack_start_s > 0 else d
              for f, d in zip(START_FACTORS, DEFAULT_STARTS, strict=True)]
    others = [f for f in FEEDERS if f != feeder]
    shares = cfg.eval_shares
    members = [
        Member("shares", "attack shares " + " / ".join(f"{100 * p:g}" for p in OFF_GRID_SHARES)
               + " % (off the training grid), evaluation windows", (part(OFF_GRID_SHARES),)),
        Member("windows", "evaluation shares at the held-out profile windows",
               (part(shares, scenarios="heldout"),)),
        Member("scaling", "(load, PV) scaling " + ", ".join(f"({lo:g}, {pv:g})" for lo, pv in SCALINGS)
               + " outside the training range", tuple(
                   part(PART_SHARES, eval_load_scale=lo, eval_pv_scale=pv) for lo, pv in SCALINGS)),
        Member("rearm", "re-arming attacks, evaluation set", (part(shares, rearm=True),)),
        Member("start", "attack start " + " / ".join(f"{s}" for s in starts) + " s (training: "
               f"{cfg.attack_start_s} s)", tuple(part(PART_SHARES, attack_start_s=s) for s in starts)),
        Member("feeders", "other feeders: " + ", ".join(others) + " (their default regulators)",
               tuple(part(PART_SHARES, on=f, drop=("regulator",)) for f in others)),
    ]
    assert tuple(m.name for m in members) == MEMBERS
    return members


def run_suite(
    policy: Callable | None,
    name: str = "generalisation",
    *,
    feeder: str = "ieee37",
    task: str = "oscillation",
    seed: int = 0,
    backend: str = "auto",
    env: dict | None = None,
    log: Callable[[str], None] | None = None,
    members: Sequence[str] | None = None,
) -> dict:
    """``policy`` (None: no defence) on every member of suite ``name`` (see the module
    docstring): ``{"suite", "feeder", "task", "seed", "backend", "members": {member:
    {"description", "episodes", "summary", "wall_s"}}, "wall_s"}``; each summary is
    :func:`derbench.evaluation.summarise` over all the member's episodes (strict JSON).
    ``members``: run only these (default: all)."""
    t0 = time.perf_counter()
    backend = resolve(backend)  # (the record names the concrete engine)
    chosen = suite_members(name, feeder=feeder, task=task, env=env)
    if members is not None:
        unknown = sorted(set(members) - {m.name for m in chosen})
        if unknown:
            raise DerbenchError(f"unknown {name} suite members {unknown}; known: {', '.join(MEMBERS)}")
        chosen = [m for m in chosen if m.name in members]
    members = {}
    for m in chosen:
        t = time.perf_counter()
        episodes = []
        for p in m.parts:
            res = evaluate(policy, feeder=p.feeder, task=task, episodes=p.episodes, seed=seed,
                           backend=backend, **p.overrides)
            episodes += [{**e, "feeder": p.feeder, **_part_fields(p)} for e in res.episodes]
        members[m.name] = {"description": m.description, "episodes": len(episodes),
                           "summary": summarise(episodes), "wall_s": time.perf_counter() - t}
        if log:
            log(f"{m.name}: {len(episodes)} episodes in {members[m.name]['wall_s']:.1f} s")
    return {"suite": name, "feeder": feeder, "task": task, "seed": seed, "backend": backend,
            "members": members, "wall_s": time.perf_counter() - t0}


def part_scenarios(part: Part, task: str, seed: int) -> tuple[list, object]:
    """``(scenarios, env)``: the :class:`~derbench.envs.scenario.Scenario` of each episode of
    ``part`` at ``seed`` (what :func:`run_suite` runs) and an env of the part's config."""
    from derbench.envs.feeder_env import make_env

    env = make_env(feeder=part.feeder, task=task, batch_size=(1,), seed=seed, backend="torch",
                   **part.overrides)
    seeds = range(seed * part.episodes, (seed + 1) * part.episodes)  # as evaluate() draws them
    return [env.sampler(k) for k in seeds], env


def _part_fields(p: Part) -> dict:
    keep = ("rearm", "attack_start_s", "scenarios")
    return {k: p.overrides[k] for k in keep if k in p.overrides}


def cut_pct(policy: float | None, base: float | None) -> float | None:
    """``100 (1 - policy / base)``; None where either is missing or ``base <= 0``."""
    if policy is None or base is None or not (math.isfinite(policy) and math.isfinite(base)) or base <= 0:
        return None
    return 100.0 * (1.0 - policy / base)


def summaries(run: dict) -> dict:
    """``{member: summary}`` of a :func:`run_suite` result."""
    return {name: mem["summary"] for name, mem in run["members"].items()}


def compare(policy: dict, none: dict, task: str) -> dict:
    """Per member the cut of the task's metric and the rewards, and the suite score (the mean
    cut over the members that have one; None if none has). ``policy`` and ``none`` map each
    member to its summary (:func:`summaries`); a member ``none`` lacks has no cut."""
    key = METRIC[task]
    out = {}
    for name, pol in policy.items():
        base = none.get(name) or {}
        out[name] = {"metric": key, "policy": pol.get(key), "none": base.get(key),
                     "cut_pct": cut_pct(pol.get(key), base.get(key)),
                     "reward": pol.get("reward"), "reward_none": base.get("reward")}
    cuts = [m["cut_pct"] for m in out.values() if m["cut_pct"] is not None]
    return {"metric": key, "members": out, "score_pct": statistics.fmean(cuts) if cuts else None}


def format_suite(policy_run: dict, none_run: dict, label: str = "policy") -> str:
    """A table per member (policy vs no defence, cut) and the suite score."""
    scored = compare(summaries(policy_run), summaries(none_run), policy_run["task"])
    lines = []
    for name, mem in policy_run["members"].items():
        c = scored["members"][name]
        cut = "n/a" if c["cut_pct"] is None else f"{c['cut_pct']:.1f} %"
        lines += [f"== {name}: {mem['description']} ({mem['episodes']} episodes)",
                  format_table([(label, mem["summary"]), ("no defense", none_run["members"][name]["summary"])]),
                  f"{c['metric']} cut: {cut}", ""]
    score = "n/a" if scored["score_pct"] is None else f"{scored['score_pct']:.1f} %"
    lines.append(f"{policy_run['suite']} suite score (mean {scored['metric']} cut over "
                 f"{len(scored['members'])} members): {score}")
    return "\n".join(lines)
