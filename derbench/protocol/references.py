"""The reference rows: constant per-phase offsets, beside no defence (docs/protocol.md,
"Reference rows").

* ``constant-hindsight``: for each test episode, the constant offset ``(a, b, c)`` that
  minimises *that episode's* scored quantity, found by a pattern search on the fast engine
  with the episode known in advance, then scored on the reference engine. No policy can know
  which episode it is in, so this is a reference with hindsight, not an agent.
* ``constant-tuned``: one constant offset for every episode, the one with the best score on
  the *validation* split (fast engine), scored on the test split (reference engine): what
  hand-tuning a constant can do without seeing the test set.

Neither is a bound: a time-varying policy may beat both. The search (:func:`pattern_search`)
is a 3 x 3 x 3 grid around the best point so far, with steps 0.06, 0.03 and 0.015 pu from
zero (zero included, so on the fast engine a searched offset is never worse than no
defence), clipped to the action box.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from derbench.errors import DerbenchError
from derbench.protocol.splits import Split

__all__ = ["STEPS", "PerEpisodeConstant", "grid_quantities", "pattern_search", "reference_cards"]

STEPS = (0.06, 0.03, 0.015)
"""The pattern search's steps, pu: from 0, ``sum(STEPS)`` reaches past the 0.1 pu box."""
SEARCH_ENGINE = "auto"
"""The fast engine the searches run on (the compiled one where it is built)."""
_CHUNK = 256  # rows per simulated batch: memory stays ~0.5 GB on IEEE 37


class PerEpisodeConstant:
    """A constant offset per split entry (``offsets[entry id]``); the runner binds it to the
    entries of each env group (:meth:`for_entries`), so row ``k`` holds entry ``k``'s offset."""

    def __init__(self, offsets: dict[str, Sequence[float]], name: str) -> None:
        self.offsets = {k: [float(x) for x in v] for k, v in offsets.items()}
        self.name = name
        self.description = {"spec": name, "kind": "reference", "offsets": self.offsets}

    def for_entries(self, entries) -> Callable:
        missing = [e.id for e in entries if e.id not in self.offsets]
        if missing:
            raise DerbenchError(f"{self.name} has no offset for episode(s) {', '.join(missing)}")
        table = torch.tensor([self.offsets[e.id] for e in entries], dtype=torch.float32)
        return lambda td: td.set("action", table.to(td.get("observation").device))

    def probe(self) -> None:  # the scorer's shape check: the table is [entries, 3] by construction
        return None


def grid_quantities(split: Split, candidates: Sequence[np.ndarray], *, backend: str = SEARCH_ENGINE,
                    chunk: int = _CHUNK, overrides: dict | None = None) -> list[np.ndarray]:
    """The scored quantity of each split entry ``i`` under each constant offset of
    ``candidates[i]`` (``[K_i, 3]``): ``[K_i]`` per entry, simulated in batches of ``chunk``."""
    from derbench.envs.feeder_env import make_env
    from derbench.protocol.runner import ListSampler, groups, scored_quantity
    from derbench.rollout import rollout

    out = [np.zeros(len(c)) for c in candidates]
    for fields, idx in groups(split):
        fields = {**fields, **(overrides or {})}
        pairs = [(i, k) for i in idx for k in range(len(candidates[i]))]
        n = min(chunk, len(pairs))
        env = make_env(feeder=split.task.feeder, task=split.task.task, batch_size=(n,), seed=0,
                       backend=backend, record_seconds=True, **fields)
        for s in range(0, len(pairs), n):
            part = pairs[s:s + n]
            padded = part + [part[-1]] * (n - len(part))
            env.sampler = ListSampler([split.entries[i].scenario for i, _ in padded])
            table = torch.tensor(np.array([candidates[i][k] for i, k in padded]), dtype=torch.float32)
            ro = rollout(env, lambda td, a=table: td.set("action", a), torch.arange(n, dtype=torch.int64),
                         trace_keys=("sim_time", "active", "vo_worst", "vi_worst"))
            q = scored_quantity(ro.trace, env.cfg, split.task.task).numpy()
            for (i, k), value in zip(part, q[:len(part)], strict=True):
                out[i][k] = float(value)
    return out


def _around(center: np.ndarray, step: float, box: float) -> np.ndarray:
    grid = np.array(list(itertools.product((-step, 0.0, step), repeat=3)))
    return np.unique(np.round(np.clip(center + grid, -box, box), 6), axis=0)


def pattern_search(split: Split, *, per_episode: bool, box: float = 0.1, backend: str = SEARCH_ENGINE,
                   steps: Sequence[float] = STEPS, overrides: dict | None = None,
                   log: Callable[[str], None] | None = None) -> dict:
    """The best constant offset(s) on ``split`` (fast engine): one per entry (``per_episode``:
    each entry's quantity minimised) or one for all (the split's score maximised).
    Returns ``{"offsets": {entry id: [a, b, c]}, "quantity": each entry's at its offset (fast
    engine), "evaluated": episodes simulated}``. ``overrides``: env fields (tests only)."""
    n = len(split.entries)
    best = [np.zeros(3) for _ in range(n)] if per_episode else np.zeros(3)
    seen: list[dict] = [{} for _ in range(n)]  # per entry: offset -> quantity
    evaluated = 0
    for step in steps:
        centers = best if per_episode else [best] * n
        cands = [np.array([c for c in _around(centers[i], step, box) if tuple(c) not in seen[i]] or
                          [centers[i]]) for i in range(n)]
        t0 = time.perf_counter()
        qs = grid_quantities(split, cands, backend=backend, overrides=overrides)
        evaluated += sum(len(c) for c in cands)
        for i in range(n):
            for c, q in zip(cands[i], qs[i], strict=True):
                seen[i][tuple(np.round(c, 6))] = q
        if per_episode:
            # least quantity; ties to the smaller offset (zero first: never worse than no defence)
            best = [np.array(min(s, key=lambda c, s=s: (s[c], float(np.abs(c).sum())))) for s in seen]
        else:
            common = set.intersection(*(set(s) for s in seen))
            none = sum(s[(0.0, 0.0, 0.0)] for s in seen)
            best = np.array(max(common, key=lambda c: (1 - sum(s[c] for s in seen) / none, -np.abs(c).sum())))
        if log is not None:
            log(f"search step {step}: {sum(len(c) for c in cands)} episodes, {time.perf_counter() - t0:.0f} s")
    offsets = best if per_episode else [best] * n
    return {"offsets": {e.id: [float(x) for x in o] for e, o in zip(split.entries, offsets, strict=True)},
            "quantity": {e.id: float(seen[i][tuple(np.round(offsets[i], 6))]) for i, e in enumerate(split.entries)},
            "evaluated": evaluated}


def reference_cards(task_id: str, *, out: str | Path, log: Callable[[str], None] | None = None) -> list[Path]:
    """Search (fast engine) and score (reference engine) both reference rows of ``task_id`` into
    ``out/cards/constant-{hindsight,tuned}_<task id>.json``; the searched offsets are kept in
    ``out/references/`` so an interrupted board does not search again."""
    from derbench.protocol.api import score
    from derbench.protocol.board import card_path, reusable_card
    from derbench.protocol.splits import load_split
    from derbench.protocol.tasks import get_task

    t = get_task(task_id)
    out = Path(out)
    paths = []
    for row, split_name, per_episode in (("constant-hindsight", "test", True), ("constant-tuned", "validation", False)):
        path = card_path(out, row, task_id)
        paths.append(path)
        if reusable_card(path):
            continue
        found = out / "references" / f"{row}_{task_id}.json"
        if found.is_file():
            offsets = json.loads(found.read_text())["offsets"]
        else:
            search = pattern_search(load_split(t, split_name), per_episode=per_episode, log=log)
            from derbench.files import write_json_atomic

            found.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(found, {"task": task_id, "split": split_name, "steps": list(STEPS), **search})
            offsets = search["offsets"]
        if not per_episode:  # one offset, from validation: the same for every test entry
            one = next(iter(offsets.values()))
            offsets = {e.id: one for e in load_split(t, "test").entries}
        score(task_id, PerEpisodeConstant(offsets, row), out=path, log=log)
    return paths
