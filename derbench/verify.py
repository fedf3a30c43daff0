"""``derbench verify``: is a run folder, a leaderboard folder or a scorecard what was written?

* a **run folder** (``derbench train --out``, a leaderboard cell): every file its
  ``manifest.json`` lists has its size and sha256 (:mod:`derbench.manifest`); beyond the
  digests, ``checkpoint.pt`` and ``policy.pt`` verify against their own seals,
  ``config.toml`` reads, ``metrics.csv`` holds the checkpoint's rows and a cell's
  ``record.json`` matches its seal and inputs (:mod:`derbench.leaderboard.seal`);
* a **leaderboard folder**: its tables against its manifest, then every ``runs/*`` cell;
* a **scorecard**: :func:`derbench.protocol.load_scorecard` (schema and sha256).

With ``rescore`` every cell's policy is scored again and compared with its record
(:mod:`derbench.leaderboard.rescore`). :func:`verify` returns one ``(file, what is wrong)``
per bad file and the notes (stale records); external loggers' files are not checked.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.manifest import MANIFEST_NAME, RUN_MANIFEST, check_manifest, read_manifest

__all__ = ["Report", "verify"]


@dataclass
class Report:
    """What :func:`verify` found: ``kind`` of the target, its bad files and notes."""

    kind: str
    files: int = 0
    bad: dict[str, str] = field(default_factory=dict)  # file -> what is wrong (the first found)
    notes: list[str] = field(default_factory=list)
    generic: set[str] = field(default_factory=set)  # files whose line is only the manifest's

    def add(self, path: Path | str, problem: str, *, generic: bool = False) -> None:
        """One line per file: a specific problem (a field, a seal) replaces the manifest's."""
        key = str(path)
        if key in self.bad and (generic or key not in self.generic):
            return
        self.bad[key] = problem
        (self.generic.add if generic else self.generic.discard)(key)


def verify(target: str | Path, *, rescore: bool = False) -> Report:
    """Check ``target`` (see the module docstring); bad input raises DerbenchError."""
    target = Path(target)
    if target.is_file():
        return _scorecard(target)
    if not target.is_dir():
        raise DerbenchError(f"{target} does not exist")
    if (target / "runs").is_dir() or (target / "leaderboard.md").exists():
        report = Report("leaderboard folder")
        _folder(report, target, None)
        for cell in sorted(p for p in (target / "runs").iterdir() if p.is_dir()) if (target / "runs").is_dir() else ():
            _run(report, cell, rescore)
        return report
    if not any((target / n).exists() for n in (MANIFEST_NAME, *RUN_MANIFEST)):
        raise DerbenchError(f"{target} is not a run folder, a leaderboard folder or a scorecard")
    report = Report("run folder")
    _run(report, target, rescore)
    return report


def _scorecard(path: Path) -> Report:
    from derbench.protocol.scorecard import load_scorecard

    report = Report("scorecard", files=1)
    if path.name == "record.json":  # a cell's record: check its folder
        report.kind = "run folder"
        _run(report, path.parent, False)
        return report
    try:
        load_scorecard(path)
    except DerbenchError as err:
        report.add(path, _strip(str(err), path))
    return report


def _folder(report: Report, folder: Path, names) -> dict | None:
    """Check ``folder`` against its manifest; the manifest, None when it is unreadable."""
    try:
        manifest = read_manifest(folder)
    except ValueError as err:
        report.add(folder / MANIFEST_NAME, str(err))
        return None
    report.files += len(manifest["files"]) + 1
    for name, problem in check_manifest(folder, manifest):
        hint = "; derbench train --resume rebuilds it from checkpoint.pt" if name == "metrics.csv" else ""
        report.add(folder / name, problem + hint, generic=True)
    for name in names or ():
        if (folder / name).is_file() and name not in manifest["files"]:
            report.add(folder / name, f"not listed in {MANIFEST_NAME}")
    return manifest


def _run(report: Report, folder: Path, rescore: bool) -> None:
    _folder(report, folder, RUN_MANIFEST)
    from derbench.algos.checkpoint import load_checkpoint, load_policy
    from derbench.algos.config import load_toml
    from derbench.algos.metricsfile import metrics_problem, metrics_state

    checks = {"config.toml": load_toml, "policy.pt": load_policy}
    for name, load in checks.items():
        if (folder / name).exists():
            _try(report, folder / name, load)
    state = _try(report, folder / "checkpoint.pt", load_checkpoint) if (folder / "checkpoint.pt").exists() else None
    rows = metrics_state(state) if isinstance(state, dict) else None
    metrics = folder / "metrics.csv"
    if rows is not None and metrics.exists():
        try:
            problem = metrics_problem(metrics.read_bytes().decode("utf-8"), *rows)
        except (OSError, UnicodeDecodeError) as err:
            problem = f"it cannot be read ({type(err).__name__})"
        if problem:
            report.add(metrics, f"{problem}; derbench train --resume rebuilds it from checkpoint.pt")
    if (folder / "record.json").exists():
        _record(report, folder, rescore)


def _record(report: Report, folder: Path, rescore: bool) -> None:
    from derbench.leaderboard.records import load_record
    from derbench.leaderboard.seal import INPUT_FILES

    path = folder / "record.json"
    if any(str(folder / name) in report.bad for name in INPUT_FILES):
        return  # a damaged input is its own line; the record is checked once the inputs are good
    rec = _try(report, path, load_record)
    if rec is None:
        return
    if rec.stale:
        report.notes.append(f"{path}: {rec.stale} (shown as stale)")
    if rescore and str(path) not in report.bad:
        from derbench.leaderboard.rescore import rescore as run_rescore

        diffs = run_rescore(folder)
        if diffs:
            more = f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""
            report.add(path, f"rescored: {diffs[0]}{more}")
        else:
            report.notes.append(f"{path}: rescored, the same numbers")


def _try(report: Report, path: Path, load):
    try:
        return load(path)
    except (DerbenchError, OSError, ValueError, KeyError, json.JSONDecodeError) as err:
        report.add(path, _strip(str(err), path))
        return None


def _strip(text: str, path: Path) -> str:
    """An error line without the path it starts with (the report names the file)."""
    for prefix in (f"{path}: ", f"{path} "):
        if text.startswith(prefix):
            return text[len(prefix):]
    return text
