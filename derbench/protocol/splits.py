"""The fixed validation and test scenario sets of every task, as hashed JSON files.

    python -m derbench.protocol.splits --write     # regenerate every file and SHA256SUMS
    python -m derbench.protocol.splits --check     # verify the files against SHA256SUMS

Training keeps the sampler's random draws (:class:`~derbench.envs.scenario.ScenarioSampler`:
shares 10..50 %, PyCIGAR's 10 profile windows ``train_starts``, load / PV 0.9..1.1, the
regulator's sensed phase). The splits are **held out**: no profile window of either is a
training window. They lie halfway between two training starts (as the sampler's two
``heldout_starts`` do, but all nine of them) and, where the profile reaches past the last
training window, after it (those windows share no second with any training window).

``test`` (72 episodes): 8 windows x shares 10 / 20 / 30 / 40 % (32), off-grid shares
12.5 / 27.5 / 42.5 / 47.5 % (8), attack-free episodes (8), and attack variants no trainer
sees, 8 each: another onset (125 s, 335 s), the re-arming attack, and a curve hijack of
another shape (``osc_offsets`` / ``imb_shift``); on a feeder with tap control the sensed
phase cycles over a, b, c; load and PV scaling are drawn once from the training ranges.
``validation`` (16 episodes): other held-out windows (the sampler's ``heldout_starts`` and a
late one), the training grid's shares, 2 attack-free episodes and another onset (155 s); no
re-arming or reshaped attack, so those stay unseen by model selection too.

A task of ``size="reduced"`` (IEEE 8500) has the same windows and groups, fewer episodes:
``test`` (16) 8 core episodes (one per window, shares 10..40 % in turn), 2 off-grid, 2
attack-free, 2 onsets (125 s, 335 s), 1 re-arming, 1 reshaped; ``validation`` (4) one core
episode per window and 1 attack-free.

A split entry is one episode: a :class:`Scenario` and the env fields it sets on top of its
task's (the variants); the scorer runs entries with equal fields as one batched env. Every
file is listed with its sha256 in ``SHA256SUMS`` (``sha256sum -c`` reads it, run in the
folder); :func:`load_split` refuses a file whose digest differs, naming the file and both
digests. The generator is deterministic: ``--write`` on the same code gives the same bytes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import asdict, dataclass, field

import numpy as np

from derbench.envs.config import EnvConfig
from derbench.envs.scenario import Scenario, ScenarioSampler
from derbench.errors import DerbenchError
from derbench.protocol.tasks import SIZES, SPLITS, SPLITS_DIR, TASKS, ProtocolTask, get_task

__all__ = [
    "FORMAT",
    "SUMS_FILE",
    "Split",
    "SplitEntry",
    "generate_split",
    "load_split",
    "recorded_digests",
    "task_sampler",
    "write_splits",
]

FORMAT, VERSION = "derbench.split", 1
SUMS_FILE = SPLITS_DIR / "SHA256SUMS"

TEST_SHARES = (0.10, 0.20, 0.30, 0.40)
OFF_GRID_SHARES = (0.125, 0.275, 0.425, 0.475)  # not on the training grid 10, 15, ..., 50 %
VALIDATION_SHARES = (0.15, 0.25, 0.35, 0.45)
TEST_ONSETS = (125, 335)  # attack_start_s (training: 200)
VALIDATION_ONSET = 155
SHAPES = {  # a hijacked curve of another shape than training's (EnvConfig defaults)
    "oscillation": {"osc_offsets": [-0.002, -0.001, 0.0, 0.001, 0.003]},  # no dead band, wider
    "imbalance": {"imb_shift": [0.1, -0.1, 0.0]},  # two phases, the other signs
}
SEED_BASE = {"test": 24_000_000, "validation": 24_100_000}  # in-episode randomness (delays)


@dataclass(frozen=True)
class SplitEntry:
    """One episode of a split: its scenario and the env fields it sets (on the task's)."""

    id: str
    group: str  # "core", "off-grid", "attack-free", "onset", "rearm", "shape" (test)
    scenario: Scenario
    env: dict = field(default_factory=dict)

    def overrides(self, task: ProtocolTask) -> dict:
        """The EnvConfig fields of this entry's env: the task's, then the entry's."""
        return {**task.env, **self.env}

    def to_json(self) -> dict:
        sc = asdict(self.scenario)
        sc["taps"] = list(sc["taps"])
        return {"id": self.id, "group": self.group, "scenario": sc, "env": dict(self.env)}

    @classmethod
    def from_json(cls, data: dict) -> SplitEntry:
        sc = dict(data["scenario"])
        sc["taps"] = tuple(int(t) for t in sc["taps"])
        return cls(id=str(data["id"]), group=str(data["group"]), scenario=Scenario(**sc),
                   env=dict(data.get("env", {})))


@dataclass(frozen=True)
class Split:
    task: ProtocolTask
    name: str
    entries: tuple[SplitEntry, ...]
    sha256: str  # of the file it was read from
    file: str  # relative to SPLITS_DIR

    def head(self, n: int | None) -> Split:
        """The first ``n`` entries (smoke runs); all of them for None."""
        if n is None:
            return self
        if n < 1:
            raise DerbenchError(f"episodes must be >= 1, got {n}")
        return Split(self.task, self.name, self.entries[:n], self.sha256, self.file)


# ------------------------------------------------------------------------------ generation
def task_sampler(task: ProtocolTask) -> ScenarioSampler:
    """The training sampler of ``task``'s feeder and env fields (its ``train_starts``), as
    :class:`~derbench.envs.feeder_env.FeederEnv` builds it; ``profile_length`` set on it."""
    from derbench.grid.feeder import load_feeder
    from derbench.grid.profiles import derive_profiles

    cfg = EnvConfig.from_overrides(**task.env)
    feeder = load_feeder(task.feeder, cfg.regulator)
    rc = feeder.regulator_control
    length = derive_profiles(feeder.name, len(feeder.load_names)).length
    sampler = ScenarioSampler(
        task=task.task, config=cfg, profile_length=length,
        default_taps=tuple(r.tap for r in feeder.regulators),
        regulator_phases=len(rc.phases) if rc else 0,
    )
    sampler.profile_length = length
    return sampler


def heldout_windows(sampler: ScenarioSampler, profile_length: int) -> tuple[list[int], list[int]]:
    """``(test, validation)`` profile starts, none of them a training start: the midpoints
    between training starts (validation: the sampler's ``heldout_starts``; test: the others)
    and late windows after the last training window (test: the middle one, validation: the
    last)."""
    train = sampler.train_starts
    mids = [int(m) for m in (train[:-1] + train[1:]) // 2]
    validation = [int(s) for s in sampler.heldout_starts]
    test = [m for m in mids if m not in validation]
    cfg = sampler.config
    span = cfg.warmup_s + cfg.episode_s
    first_late, last = int(train[-1]) + span, profile_length - span
    if first_late > last or len(test) < 7:
        raise DerbenchError("the splits need PyCIGAR's 10 training windows and a profile reaching "
                            f"past them (late windows from {first_late} s, the last start is {last} s)")
    # windows after the training ones, which share no second with any of them
    test.append((first_late + last) // 2)
    validation.append(last)
    return test, validation


def generate_split(task: ProtocolTask | str, split: str) -> list[SplitEntry]:
    """The entries of ``split`` of ``task`` (see the module docstring); deterministic."""
    task = get_task(task)
    if split not in SPLITS:
        raise DerbenchError(f"unknown split {split!r}; known splits: {', '.join(SPLITS)}")
    sampler = task_sampler(task)
    test_w, val_w = heldout_windows(sampler, sampler.profile_length)
    cfg = sampler.config
    phases = max(sampler.regulator_phases, 1)
    # load and PV scaling: drawn once from the training ranges (seeded by the task and split)
    seed = int.from_bytes(hashlib.sha256(f"{task.id}/{split}".encode()).digest()[:8], "little")
    rng = np.random.default_rng(seed)
    entries: list[SplitEntry] = []

    def add(group: str, window: int, share: float, *, attack: str | None = None, env=None, k=None):
        n = len(entries)
        phase = (k if k is not None else n) % phases
        sc = Scenario(
            attack or task.task, float(share), int(window),
            round(float(rng.uniform(*cfg.load_scale)), 4), round(float(rng.uniform(*cfg.pv_scale)), 4),
            tuple(sampler.default_taps), SEED_BASE[split] + n, phase if sampler.regulator_phases else 0,
        )
        entries.append(SplitEntry(f"{split}-{n:03d}", group, sc, dict(env or {})))

    if task.size == "reduced":
        _reduced(split, test_w, val_w, task, add)
    elif split == "test":
        for w, window in enumerate(test_w):
            for s, share in enumerate(TEST_SHARES):
                add("core", window, share, k=w + s)
        for w in (0, 4):
            for share in OFF_GRID_SHARES:
                add("off-grid", test_w[w], share)
        for w, window in enumerate(test_w):
            add("attack-free", window, 0.0, attack="none", k=w)
        for onset, ws in zip(TEST_ONSETS, ((1, 5), (5, 1)), strict=True):
            for w in ws:
                for share in (0.2, 0.4):
                    add("onset", test_w[w], share, env={"attack_start_s": onset})
        for w in (2, 6):
            for share in TEST_SHARES:
                add("rearm", test_w[w], share, env={"rearm": True})
        for w in (3, 7):
            for share in TEST_SHARES:
                add("shape", test_w[w], share, env=SHAPES[task.task])
    else:
        for w in (0, 1):
            for s, share in enumerate(VALIDATION_SHARES):
                add("core", val_w[w], share, k=w + s)
        for share in VALIDATION_SHARES:
            add("core", val_w[2], share)
        for w in (0, 1):
            add("attack-free", val_w[w], 0.0, attack="none")
        for w in (0, 1):
            add("onset", val_w[w], 0.3, env={"attack_start_s": VALIDATION_ONSET})
    assert len(entries) == SIZES[task.size][split], (task.id, split, len(entries))
    return entries


def _reduced(split: str, test_w: list[int], val_w: list[int], task: ProtocolTask, add) -> None:
    """The entries of a reduced split (see the module docstring), through ``add``."""
    if split == "test":
        for w, window in enumerate(test_w):
            add("core", window, TEST_SHARES[w % len(TEST_SHARES)], k=w)
        add("off-grid", test_w[0], OFF_GRID_SHARES[1])
        add("off-grid", test_w[4], OFF_GRID_SHARES[2])
        for w in (1, 5):
            add("attack-free", test_w[w], 0.0, attack="none")
        for onset, w, share in zip(TEST_ONSETS, (1, 5), (0.2, 0.4), strict=True):
            add("onset", test_w[w], share, env={"attack_start_s": onset})
        add("rearm", test_w[2], 0.3, env={"rearm": True})
        add("shape", test_w[3], 0.3, env=SHAPES[task.task])
    else:
        for w, share in enumerate(VALIDATION_SHARES[1:]):
            add("core", val_w[w], share)
        add("attack-free", val_w[0], 0.0, attack="none")


def _file_bytes(task: ProtocolTask, split: str, entries: list[SplitEntry]) -> bytes:
    data = {
        "format": FORMAT, "version": VERSION, "task": task.id, "split": split,
        "feeder": task.feeder, "attack": task.task, "env": task.env,
        "episodes": len(entries), "entries": [e.to_json() for e in entries],
    }
    return (json.dumps(data, indent=1) + "\n").encode()


def write_splits(tasks=None) -> list[str]:
    """(Re)write every split file of ``tasks`` (default: all) and ``SHA256SUMS``."""
    sums = recorded_digests(missing_ok=True)
    written = []
    for task in (tasks or TASKS.values()):
        task = get_task(task)
        for split in SPLITS:
            raw = _file_bytes(task, split, generate_split(task, split))
            path = task.split_path(split)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(raw)
            rel = task.split_files[split]
            sums[rel] = hashlib.sha256(raw).hexdigest()
            written.append(rel)
    SUMS_FILE.write_text("".join(f"{h}  {rel}\n" for rel, h in sorted(sums.items())))
    return written


# ------------------------------------------------------------------------------- loading
def recorded_digests(*, missing_ok: bool = False) -> dict[str, str]:
    """``SHA256SUMS`` as ``{relative path: sha256}``."""
    if not SUMS_FILE.is_file():
        if missing_ok:
            return {}
        raise DerbenchError(f"{SUMS_FILE} is missing: the split files cannot be verified")
    out = {}
    for line in SUMS_FILE.read_text().splitlines():
        if line.strip():
            digest, rel = line.split(None, 1)
            out[rel.strip().lstrip("*")] = digest
    return out


def load_split(task: ProtocolTask | str, split: str = "test") -> Split:
    """The entries of ``split`` of ``task``, after checking the file's sha256 against
    ``SHA256SUMS``: a file that differs is refused in one line naming it and both digests."""
    task = get_task(task)
    path = task.split_path(split)  # (an unknown split: one line)
    rel = task.split_files[split]
    recorded = recorded_digests().get(rel)
    if recorded is None:
        raise DerbenchError(f"{SUMS_FILE.name} lists no digest for {rel}: it cannot be verified")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DerbenchError(f"split file {path} cannot be read ({err.strerror or err})") from None
    actual = hashlib.sha256(raw).hexdigest()
    if actual != recorded:
        raise DerbenchError(
            f"split file {path} is not the recorded one: sha256 {actual}, {SUMS_FILE.name} "
            f"records {recorded} (edited or damaged; restore it from the package)"
        )
    data = json.loads(raw)
    if data.get("format") != FORMAT or data.get("version") != VERSION or data.get("task") != task.id:
        raise DerbenchError(f"split file {path} is not a {FORMAT} v{VERSION} file of {task.id}")
    entries = tuple(SplitEntry.from_json(e) for e in data["entries"])
    return Split(task, split, entries, actual, rel)


def _main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m derbench.protocol.splits", description=__doc__.split("\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", action="store_true", help="regenerate every split file and SHA256SUMS")
    g.add_argument("--check", action="store_true", help="verify every split file against SHA256SUMS")
    args = p.parse_args(argv)
    if args.write:
        for rel in write_splits():
            print(f"wrote {rel}")
        return 0
    bad = 0
    for task in TASKS.values():
        for split in SPLITS:
            try:
                s = load_split(task, split)
                print(f"ok {s.file} ({len(s.entries)} episodes)")
            except DerbenchError as err:
                print(f"FAILED: {err}", file=sys.stderr)
                bad += 1
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
