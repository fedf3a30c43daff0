"""Run a split's episodes exactly: each entry's own :class:`Scenario`, entries with equal env
fields as one batched env, and the per-episode quantities the score and KPIs need.

:class:`~derbench.envs.feeder_env.FeederEnv` picks a row's scenario by calling its
``sampler`` with the row's scenario seed. :class:`ListSampler` stands in for it on an env
the runner built (nothing in the env changes): seed ``k`` is the ``k``-th given scenario, so
resetting with scenario seeds ``0..n-1`` runs exactly the split's entries, with their own
``Scenario.seed`` (the inverters' delays) inside.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence

import torch

from derbench.der.inverter import DEFEND
from derbench.envs.feeder_env import make_env
from derbench.errors import DerbenchError
from derbench.evaluation import episode_metrics
from derbench.protocol.splits import Split, SplitEntry
from derbench.protocol.window import scoring_window, window_terms
from derbench.rollout import TRACE_KEYS, rollout, zero_policy

__all__ = ["ANSI_RANGE_A", "IMBALANCE_LIMIT", "ListSampler", "episode_values", "run_split", "run_splits",
           "scored_quantity"]

IMBALANCE_LIMIT = 0.01
"""The imbalance target (VI 1 %): the paper's policy brings the largest imbalance 'from 3 %
to less than 1 %'; only VI above it is scored."""
ANSI_RANGE_A = (0.95, 1.05)
"""ANSI C84.1 range A (service voltage), pu: the safety cost counts node-seconds outside it."""
_KEYS = (*TRACE_KEYS, "inv_p", "p_avail")


class ListSampler:
    """``FeederEnv.sampler`` for given scenarios: scenario seed ``k`` -> the ``k``-th one."""

    def __init__(self, scenarios: Sequence) -> None:
        self.scenarios = list(scenarios)

    def __call__(self, seed: int):
        k = int(seed)
        if not 0 <= k < len(self.scenarios):
            raise DerbenchError(f"scenario seed {k} is not one of the {len(self.scenarios)} given scenarios")
        return self.scenarios[k]


def groups(split: Split) -> list[tuple[dict, list[int]]]:
    """``(env fields, entry indices)`` per distinct env of the split's entries, in order."""
    out: dict[str, tuple[dict, list[int]]] = {}
    for i, e in enumerate(split.entries):
        fields = e.overrides(split.task)
        out.setdefault(json.dumps(fields, sort_keys=True), (fields, []))[1].append(i)
    return list(out.values())


def run_split(
    policy: Callable | None,
    split: Split,
    *,
    backend: str = "opendss",
    device: str | torch.device = "cpu",
    overrides: dict | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """``policy`` (a TensorDict callable; None: no defence) on every entry of ``split``:
    ``{"episodes": one dict per entry in the split's order (:func:`episode_values`),
    "engine": the engine's name, "windows": one per env group}``. ``overrides``: env fields
    on top of every entry's (tests shorten episodes with them; a score never uses them)."""
    return run_splits([policy], split, backend=backend, device=device, overrides=overrides, log=log)[0]


ROWS_PER_ENV = 160
"""Rows of one batched env when several agents run a split together: per-second Python and
torch work is shared by the rows, while the memory of the reference engine grows with them."""


def run_splits(
    policies: Sequence[Callable | None],
    split: Split,
    *,
    backend: str = "opendss",
    device: str | torch.device = "cpu",
    overrides: dict | None = None,
    log: Callable[[str], None] | None = None,
    rows: int = ROWS_PER_ENV,
) -> list[dict]:
    """:func:`run_split` of each policy, with several policies' copies of an env group's
    entries stepped as one batch (up to ``rows`` rows): policy ``k`` acts on its own block of
    rows. A row's numbers do not depend on its batch (:mod:`derbench.rowwise`), so each result
    is the one :func:`run_split` gives alone."""
    outs: list[list[dict | None]] = [[None] * len(split.entries) for _ in policies]
    engine, windows = None, []
    rows = rows_that_fit(split.task.feeder, backend, rows)
    for fields, idx in groups(split):
        fields = {**fields, **(overrides or {})}
        t0 = time.perf_counter()
        n = len(idx)
        entries = [split.entries[i] for i in idx]
        per_env = max(1, rows // n)
        env = None
        for first in range(0, len(policies), per_env):
            block = list(range(first, min(first + per_env, len(policies))))
            if env is None or env.batch_size[0] != n * len(block):
                env = make_env(feeder=split.task.feeder, task=split.task.task, batch_size=(n * len(block),),
                               seed=0, backend=backend, record_seconds=True, device=device, **fields)
            env.sampler = ListSampler([e.scenario for e in entries] * len(block))
            acts = [_bound(policies[k], entries) for k in block]
            ro = rollout(env, _blocks(acts, n), torch.arange(n * len(block), dtype=torch.int64), trace_keys=_KEYS)
            values = episode_values(ro, env.cfg, split.task.task, entries * len(block))
            for j, k in enumerate(block):
                for i, v in zip(idx, values[j * n:(j + 1) * n], strict=True):
                    outs[k][i] = v
        engine = env.backend_name
        start, end = scoring_window(env.cfg, split.task.task)
        windows.append({"env": fields, "episodes": n, "start_s": start, "end_s": end,
                        "terms": window_terms(env.cfg, split.task.task)})
        if log is not None:
            log(f"{n} episode(s) x {len(policies)} agent(s) with env {fields or '{}'}: "
                f"{time.perf_counter() - t0:.1f} s")
    return [{"episodes": out, "engine": engine, "windows": windows} for out in outs]


def rows_that_fit(feeder: str, backend: str, rows: int) -> int:
    """``rows``, or fewer where that many would take more than half the memory available
    (:mod:`derbench.limits`' estimate; IEEE 8500 on OpenDSS holds ~500 MiB a row)."""
    from derbench.limits import available_bytes, row_bytes

    have = available_bytes()
    if have is None:
        return rows
    return max(1, min(rows, int(0.5 * have) // row_bytes(feeder, backend)))


def _bound(policy, entries) -> Callable:
    if policy is None:
        return zero_policy
    return policy.for_entries(entries) if hasattr(policy, "for_entries") else policy


def _blocks(acts: Sequence[Callable], n: int) -> Callable:
    """One policy over ``len(acts)`` blocks of ``n`` rows: block ``k``'s rows act by ``acts[k]``."""
    if len(acts) == 1:
        return acts[0]

    def act(td):
        parts = [acts[k](td[k * n:(k + 1) * n].clone(False)).get("action") for k in range(len(acts))]
        return td.set("action", torch.cat(parts, 0))

    return act


def scored_quantity(tr, cfg, task: str) -> torch.Tensor:
    """``[B]``: each episode's scored quantity, the integral over the scoring window of the
    worst VO (oscillation) or of the worst VI above the 1 % target (imbalance)."""
    t, active = tr["sim_time"], tr["active"]
    start, end = scoring_window(cfg, task)
    scored = active & (t >= start) & (t < end)
    if task == "oscillation":
        per_s = tr["vo_worst"]
    else:
        per_s = (tr["vi_worst"] - IMBALANCE_LIMIT).clamp_min(0.0)
    return (per_s * scored).sum(-1)  # 1 s per sample: an integral in (VO or pu) x s


def episode_values(ro, cfg, task: str, entries: Sequence[SplitEntry]) -> list[dict]:
    """Per episode: the scored ``quantity`` and the KPIs' raw values (docs/protocol.md)."""
    tr = ro.trace
    active = tr["active"]
    start, end = scoring_window(cfg, task)
    quantity = scored_quantity(tr, cfg, task)
    v = tr["v"]
    lo, hi = ANSI_RANGE_A
    outside = (((v < lo) | (v > hi)) & active.unsqueeze(-1)).sum((-1, -2))
    share = torch.tensor([e.scenario.share for e in entries], dtype=torch.float64).view(-1, 1, 1)
    p_def_avail = tr["p_avail"] * (1.0 - share)
    curtailed = ((p_def_avail - tr["inv_p"][:, :, DEFEND]).clamp_min(0.0).sum(-1) * active).sum(-1) / 3600.0
    n_active = active.sum(-1).clamp_min(1)
    offset = (tr["offsets"].abs().mean(-1) * active).sum(-1) / n_active
    base = episode_metrics(ro, cfg)
    out = []
    for k, entry in enumerate(entries):
        m = base[k]
        out.append({
            "id": entry.id, "group": entry.group, "attack": entry.scenario.attack,
            "window": [start, end], "quantity": float(quantity[k]),
            "vo_attack_mean": m["vo_attack_mean"], "vo_attack_max": m["vo_attack_max"],
            "vi_attack_mean": m["vi_attack_mean"], "vi_attack_max": m["vi_attack_max"],
            "safety_node_s": int(outside[k]), "curtailed_kwh": float(curtailed[k]),
            "mean_abs_offset": float(offset[k]), "reward": m["reward"],
            "converged": bool(m["converged"]), "failed_at_s": m["failed_at_s"],
        })
    return out



