"""A trained cell's record (``record.json``): its learning curve, cost and final evaluation,
and when a saved record may stand for a run again.

A record is written sealed (:mod:`derbench.leaderboard.seal`): it is read only when its
fields and the files it was computed from are what was written; a record of another
derbench version is read as *stale* (``RunRecord.stale`` names the version)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from derbench.algos.config import TrainConfig, to_dict
from derbench.algos.resume import config_changes
from derbench.errors import DerbenchError
from derbench.files import write_json_atomic
from derbench.leaderboard.seal import check_seal, record_inputs, seal_record

__all__ = ["RECORD_VERSION", "RunRecord", "convergence", "load_record", "read_json", "reusable_record",
           "suite_summary", "write_record"]

RECORD_VERSION = 4  # 2: PyCIGAR-faithful model (issue 8), steady-state metrics, suites; 3: tap control;
# 4: the generalisation suite (issue 13); the earlier suites["generalisation"] is now "fresh"


@dataclass
class RunRecord:
    """One trained run: its learning curve, cost and final evaluation."""

    algo: str
    task: str
    seed: int
    feeder: str
    config: dict
    curve_epochs: list[int]  # 0 (the initial policy) and each evaluated epoch; [] if eval_every=0
    curve_reward: list[float]
    curve_wall_s: list[float]  # cumulative training wall time at each curve point
    epochs: int
    train_wall_s: float  # sum of the training epochs' wall time (no evaluation)
    run_wall_s: float  # everything: training, curve evaluations, checkpoints, final evaluation
    env_steps: int
    final: dict  # summary of evaluate() on the final policy at eval_seed
    initial: dict  # the same for the initial policy
    eval_seed: int
    out_dir: str
    version: int = RECORD_VERSION
    extra: dict = field(default_factory=dict)
    suites: dict = field(default_factory=dict)  # final policy: SUITES name -> summary
    initial_suites: dict = field(default_factory=dict)
    stale: str = field(default="", compare=False)  # read from another version (not in the file)

    @property
    def final_reward(self) -> float:
        return float(self.final["reward"])

    def convergence(self, fraction: float = 0.95) -> tuple[int | None, float | None]:
        return convergence(self.curve_epochs, self.curve_reward, self.curve_wall_s, fraction)

    def to_json(self) -> dict:
        data = asdict(self)
        del data["stale"]
        return data

    @classmethod
    def from_json(cls, data: dict) -> RunRecord:
        """The record of ``data`` (its ``"seal"`` is :func:`load_record`'s to check)."""
        return cls(**{k: v for k, v in data.items() if k not in ("seal", "stale")})


def suite_summary(suites: dict, name: str) -> dict | None:
    """Suite ``name`` of a record's (or a baseline's) ``suites``, None where it has none.

    Records before version 4 hold the 'fresh' suite under 'generalisation', as one summary;
    the generalisation suite (issue 13) is ``{"members": ...}``: each is told by its shape, so
    an old record is never read as having the new suite."""
    entry = suites.get(name)
    if name == "generalisation":
        return entry if isinstance(entry, dict) and isinstance(entry.get("members"), dict) else None
    if name == "fresh" and entry is None:
        old = suites.get("generalisation")
        return old if isinstance(old, dict) and "members" not in old else None
    return entry


def convergence(
    epochs: Sequence[int],
    rewards: Sequence[float],
    wall_s: Sequence[float] | None = None,
    fraction: float = 0.95,
) -> tuple[int | None, float | None]:
    """``(epoch, wall_s)`` at which a curve first reaches ``fraction`` of its final improvement.

    The threshold is ``r[0] + fraction * (r[-1] - r[0])``; ``(None, None)`` when the curve did
    not improve (``r[-1] <= r[0]``) or has fewer than two points.
    """
    if len(epochs) != len(rewards) or (wall_s is not None and len(wall_s) != len(epochs)):
        raise ValueError("epochs, rewards and wall_s must have the same length")
    if len(rewards) < 2 or not rewards[-1] > rewards[0]:
        return None, None
    threshold = rewards[0] + fraction * (rewards[-1] - rewards[0])
    for k, r in enumerate(rewards):
        if r >= threshold:
            return int(epochs[k]), (float(wall_s[k]) if wall_s is not None else None)
    return int(epochs[-1]), (float(wall_s[-1]) if wall_s is not None else None)  # pragma: no cover


def write_record(path: Path, rec: RunRecord) -> Path:
    """``rec`` sealed with the digests of its fields and of the cell's files, atomically."""
    return write_json_atomic(path, seal_record(rec.to_json(), record_inputs(path.parent, rec.feeder)))


def load_record(path: Path) -> RunRecord:
    """The verified record at ``path``: a torn, edited or foreign one raises DerbenchError in
    one line (naming the field, or the input file, that does not match)."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise DerbenchError(f"{path} is damaged (not a readable JSON record)")
    stale = check_seal(path, data)
    try:
        rec = RunRecord.from_json(data)
    except TypeError as err:
        raise DerbenchError(f"{path} is damaged (not a derbench record: {err})") from None
    rec.stale = stale
    return rec


def reusable_record(path: Path, cfg: TrainConfig, eval_seed: int, *, force: bool = False) -> RunRecord | None:
    """The record at ``path`` when it is this model's run of ``cfg`` at ``eval_seed``; None when
    there is none. A damaged, edited or another run's record raises DerbenchError, or with
    ``force`` is None too (the caller retrains over it)."""
    if not path.is_file():
        return None
    try:
        rec = load_record(path)
    except DerbenchError as err:
        if force:
            return None
        raise DerbenchError(f"{err}; use another folder or pass --force to retrain it") from None
    if rec.version == RECORD_VERSION and rec.config == to_dict(cfg) and rec.eval_seed == eval_seed:
        return rec
    if force:
        return None
    if rec.version != RECORD_VERSION:
        raise DerbenchError(
            f"{path.parent} holds a run of an older model (record version {rec.version}, now "
            f"{RECORD_VERSION}); its numbers no longer hold: use another folder"
        )
    changes = config_changes(rec.config, to_dict(cfg))
    if rec.eval_seed != eval_seed:
        changes.append(f"eval_seed: {rec.eval_seed!r} -> {eval_seed!r}")
    raise DerbenchError(
        f"{path.parent} holds a different run (changed: {', '.join(changes)}); use another folder "
        "or pass --force to retrain it"
    )


def read_json(path: Path):
    """The JSON in ``path``, or None when it is missing or unreadable (torn, foreign)."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
