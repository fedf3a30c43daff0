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
_CHUNK = 256  # rows per simulated batch (fewer where memory is short): ~0.5 GB on IEEE 37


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
                    chunk: int = _CHUNK, overrides: dict | None = None,
                    on_chunk: Callable[[list[tuple[int, int, float]]], None] | None = None) -> list[np.ndarray]:
    """The scored quantity of each split entry ``i`` under each constant offset of
    ``candidates[i]`` (``[K_i, 3]``): ``[K_i]`` per entry, simulated in batches of equal size
    (the last is not mostly padding) of at most ``chunk`` rows, or as many as fit in half the
    free memory. ``on_chunk`` gets each batch's ``(i, k, quantity)`` as soon as it is done."""
    from derbench.envs.engine import resolve
    from derbench.envs.feeder_env import make_env
    from derbench.protocol.runner import ListSampler, groups, rows_that_fit, scored_quantity
    from derbench.rollout import rollout

    chunk = rows_that_fit(split.task.feeder, resolve(backend), chunk)
    out = [np.zeros(len(c)) for c in candidates]
    for fields, idx in groups(split):
        fields = {**fields, **(overrides or {})}
        pairs = [(i, k) for i in idx for k in range(len(candidates[i]))]
        if not pairs:
            continue
        n = -(-len(pairs) // -(-len(pairs) // chunk))  # rows per batch: the fewest batches, even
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
            done = [(i, k, float(value)) for (i, k), value in zip(part, q[:len(part)], strict=True)]
            for i, k, value in done:
                out[i][k] = value
            if on_chunk is not None:
                on_chunk(done)
    return out


def _around(center: np.ndarray, step: float, box: float) -> np.ndarray:
    grid = np.array(list(itertools.product((-step, 0.0, step), repeat=3)))
    return np.unique(np.round(np.clip(center + grid, -box, box), 6), axis=0)


def _key(offset) -> tuple[float, ...]:
    return tuple(float(x) for x in np.round(np.asarray(offset, dtype=float), 6))


def _load_progress(path: Path | None, header: dict, n: int, log) -> list[dict]:
    """The quantities a killed search of the same split, engine and steps had simulated."""
    seen: list[dict] = [{} for _ in range(n)]
    if path is None or not path.is_file():
        return seen
    try:
        saved = json.loads(path.read_text())
        if {k: saved.get(k) for k in header} != header:
            raise ValueError("another search")
        for i, rows in enumerate(saved["seen"]):
            for *offset, q in rows:
                seen[i][_key(offset)] = float(q)
    except (ValueError, KeyError, TypeError, IndexError) as err:
        if log is not None:
            log(f"search progress {path.name} not reused ({err}): searching afresh")
        return [{} for _ in range(n)]
    if log is not None:
        log(f"search progress {path.name}: {sum(map(len, seen))} episodes reused")
    return seen


def pattern_search(split: Split, *, per_episode: bool, box: float = 0.1, backend: str = SEARCH_ENGINE,
                   steps: Sequence[float] = STEPS, overrides: dict | None = None,
                   progress: str | Path | None = None,
                   log: Callable[[str], None] | None = None) -> dict:
    """The best constant offset(s) on ``split`` (fast engine): one per entry (``per_episode``:
    each entry's quantity minimised) or one for all (the split's score maximised).
    Returns ``{"offsets": {entry id: [a, b, c]}, "quantity": each entry's at its offset (fast
    engine), "evaluated": episodes simulated}``. ``overrides``: env fields (tests only).
    ``progress``: a JSON file that holds every simulated quantity, rewritten after each batch;
    a search of the same split, engine, steps and box started again simulates only the rest."""
    from derbench.envs.engine import resolve
    from derbench.files import write_json_atomic

    n = len(split.entries)
    progress = Path(progress) if progress is not None else None
    header = {"split": split.sha256, "entries": [e.id for e in split.entries], "engine": resolve(backend),
              "steps": [float(x) for x in steps], "box": float(box), "per_episode": per_episode,
              "overrides": overrides or {}}
    known = _load_progress(progress, header, n, log)  # per entry: offset -> quantity, all simulated
    seen: list[dict] = [{} for _ in range(n)]  # per entry: the offsets this search has visited

    def save(done: list[tuple[int, int, float]], todo: list[np.ndarray]) -> None:
        for i, k, q in done:
            known[i][_key(todo[i][k])] = q
        if progress is not None:
            write_json_atomic(progress, {**header, "seen": [[[*c, q] for c, q in s.items()] for s in known]})
        if log is not None:
            log(f"search batch of {len(done)} episodes done, {sum(map(len, known))} simulated in all")

    best = [np.zeros(3) for _ in range(n)] if per_episode else np.zeros(3)
    evaluated = 0
    for step in steps:
        centers = best if per_episode else [best] * n
        cands = [np.array([c for c in _around(centers[i], step, box) if _key(c) not in seen[i]] or
                          [centers[i]]) for i in range(n)]
        todo = [np.array([c for c in cands[i] if _key(c) not in known[i]]).reshape(-1, 3) for i in range(n)]
        t0 = time.perf_counter()
        grid_quantities(split, todo, backend=backend, overrides=overrides,
                        on_chunk=lambda done, t=todo: save(done, t))
        for i in range(n):  # a resumed search visits what it would have, in the same order
            for c in cands[i]:
                seen[i][_key(c)] = known[i][_key(c)]
        evaluated += sum(len(c) for c in cands)
        if per_episode:
            # least quantity; ties to the smaller offset (zero first: never worse than no defence)
            best = [np.array(min(s, key=lambda c, s=s: (s[c], float(np.abs(c).sum())))) for s in seen]
        else:
            common = set.intersection(*(set(s) for s in seen))
            none = sum(s[(0.0, 0.0, 0.0)] for s in seen)
            best = np.array(max(common, key=lambda c: (1 - sum(s[c] for s in seen) / none, -np.abs(c).sum())))
        if log is not None:
            log(f"search step {step}: {sum(len(c) for c in cands)} episodes "
                f"({sum(len(c) for c in todo)} simulated), {time.perf_counter() - t0:.0f} s")
    offsets = best if per_episode else [best] * n
    return {"offsets": {e.id: [float(x) for x in o] for e, o in zip(split.entries, offsets, strict=True)},
            "quantity": {e.id: float(seen[i][_key(offsets[i])]) for i, e in enumerate(split.entries)},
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
            found.parent.mkdir(parents=True, exist_ok=True)
            search = pattern_search(load_split(t, split_name), per_episode=per_episode, log=log,
                                    progress=found.with_suffix(".progress.json"))
            from derbench.files import write_json_atomic

            write_json_atomic(found, {"task": task_id, "split": split_name, "steps": list(STEPS), **search})
            offsets = search["offsets"]
        if not per_episode:  # one offset, from validation: the same for every test entry
            one = next(iter(offsets.values()))
            offsets = {e.id: one for e in load_split(t, "test").entries}
        score(task_id, PerEpisodeConstant(offsets, row), out=path, baselines=out / "baselines", log=log)
    return paths
