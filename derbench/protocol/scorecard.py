"""The scorecard: the record ``derbench score`` writes, a versioned, documented JSON schema
(:data:`SCHEMA`, docs/protocol.md "The scorecard"), sealed with a sha256 over its own fields.

A scorecard states what was scored (task id, split file and its sha256, the feeder data
files' digests), on what (engine, hardware, derbench and torch versions), the runs' scores
(``score``: per run, their IQM and its 95 % stratified bootstrap CI over runs, the
per-episode quantities) and the KPIs. ``sha256`` is the digest of the canonical JSON of
every other field (sorted keys, no spaces), so an edited scorecard is refused by
:func:`load_scorecard`, as is one of another ``schema_version``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
from importlib import metadata
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.files import write_json_atomic
from derbench.machine import cpu_model

__all__ = [
    "FORMAT", "SCHEMA", "SCHEMA_VERSION", "feeder_files", "hardware", "load_scorecard",
    "package_version", "save_scorecard", "seal", "validate",
]

FORMAT = "derbench.scorecard"
SCHEMA_VERSION = 1

_num = {"type": "number"}
_opt_num = {"type": ["number", "null"]}
SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "derbench scorecard",
    "type": "object",
    "required": ["format", "schema_version", "derbench_version", "task", "split", "engine",
                 "hardware", "feeder_files", "seeds", "agents", "score", "kpis", "sha256"],
    "properties": {
        "format": {"const": FORMAT},
        "schema_version": {"const": SCHEMA_VERSION},
        "derbench_version": {"type": "string", "description": "importlib.metadata.version('derbench')"},
        "created": {"type": "string", "description": "UTC time of writing, ISO 8601"},
        "task": {"type": "object", "required": ["id", "feeder", "attack", "version", "env"],
                 "description": "the protocol task (derbench.protocol.tasks)"},
        "split": {"type": "object", "required": ["name", "file", "sha256", "episodes", "complete"],
                  "description": "the split file (relative to derbench/protocol/splits), its "
                                 "sha256, the episodes scored (a prefix with --episodes: complete false)"},
        "window": {"type": "array", "items": {"type": "object"},
                   "description": "per env group of the split: its env fields, episodes, the scoring "
                                  "window [start_s, end_s) and the terms of its start"},
        "engine": {"type": "string", "description": "the power-flow engine (backend) that simulated"},
        "hardware": {"type": "object", "required": ["cpu", "torch", "threads"]},
        "feeder_files": {"type": "object", "additionalProperties": {"type": "string"},
                         "description": "path under feeders/ -> sha256 of every data file the feeder reads"},
        "seeds": {"type": "object", "required": ["scenario_seeds_sha256", "bootstrap"]},
        "agents": {"type": "array", "items": {"type": "object", "required": ["spec", "kind"]},
                   "description": "one per run, in the order of score.runs"},
        "score": {
            "type": "object", "required": ["metric", "runs", "iqm", "ci", "per_episode"],
            "properties": {
                "metric": {"type": "string"},
                "runs": {"type": "array", "items": _num, "description": "the primary score of each run"},
                "iqm": _num,
                "ci": {"type": ["array", "null"], "items": _num, "minItems": 2, "maxItems": 2,
                       "description": "95 % stratified bootstrap CI of the IQM over runs; null for one run"},
                "episode_ci": {"type": "array", "items": _num,
                               "description": "per run, 95 % bootstrap CI over the episodes"},
                "failed": {"type": "array", "items": {"type": "integer"}},
                "per_episode": {"type": "array", "items": {"type": "object", "required": ["id", "none", "policy"]},
                                "description": "each episode's quantity: no defence's and each run's"},
            },
        },
        "kpis": {"type": "object", "required": ["runs", "none"],
                 "description": "per run and for no defence: derbench.protocol.scoring.kpis"},
        "sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$",
                   "description": "sha256 of the canonical JSON of every other field"},
    },
}
_TYPES = {"object": dict, "array": list, "string": str, "integer": int, "number": (int, float),
          "null": type(None)}


def canonical(data: dict) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def seal(card: dict) -> dict:
    """``card`` with ``sha256`` set to the digest of its other fields."""
    body = {k: v for k, v in card.items() if k != "sha256"}
    return {**body, "sha256": hashlib.sha256(canonical(body)).hexdigest()}


def validate(card: dict, where: str = "scorecard") -> None:
    """Check ``card`` against :data:`SCHEMA` (required fields and their JSON types)."""
    if not isinstance(card, dict):
        raise DerbenchError(f"{where} is not a JSON object")
    if card.get("format") != FORMAT:
        raise DerbenchError(f"{where} is not a derbench scorecard (format {card.get('format')!r})")
    if card.get("schema_version") != SCHEMA_VERSION:
        raise DerbenchError(f"{where} has scorecard schema version {card.get('schema_version')!r}; this "
                            f"derbench reads version {SCHEMA_VERSION} (rescore the agent)")

    def check(obj, schema, path):
        for key in schema.get("required", ()):
            if key not in obj:
                raise DerbenchError(f"{where} lacks {path}{key}")
        for key, sub in schema.get("properties", {}).items():
            if key not in obj or "type" not in sub:
                continue
            types = sub["type"] if isinstance(sub["type"], list) else [sub["type"]]
            value = obj[key]
            ok = any(isinstance(value, _TYPES[t]) and not (t in ("number", "integer") and isinstance(value, bool))
                     for t in types)
            if not ok:
                raise DerbenchError(f"{where}: {path}{key} should be {' or '.join(types)}")
            if isinstance(value, dict):
                check(value, sub, f"{path}{key}.")

    check(card, SCHEMA, "")


def save_scorecard(card: dict, path: str | os.PathLike) -> Path:
    card = seal(card)
    validate(card)
    return write_json_atomic(path, card)


def load_scorecard(path: str | os.PathLike) -> dict:
    """Read a scorecard: another schema version, or content that does not match its sha256
    (an edited file), is refused in one line."""
    path = Path(path)
    try:
        card = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DerbenchError(f"{path} is not a readable JSON scorecard ({err})") from None
    validate(card, str(path))
    stored = card.get("sha256")
    if seal(card)["sha256"] != stored:
        raise DerbenchError(f"{path} was edited after it was written: its content does not match its sha256")
    return card


# -------------------------------------------------------------------------------- what ran
def package_version() -> str:
    try:
        return metadata.version("derbench")
    except metadata.PackageNotFoundError:  # pragma: no cover (a source tree without install)
        return "unknown"


def hardware() -> dict:
    import torch

    cpu = cpu_model()
    return {"cpu": cpu, "cores": os.cpu_count(), "os": f"{platform.system()} {platform.release()}",
            "python": platform.python_version(), "torch": torch.__version__,
            "threads": torch.get_num_threads()}


_REF = re.compile(r"^\s*(redirect|compile|buscoords)\s+(\S+)", re.IGNORECASE)


def feeder_files(feeder: str, regulator: str | None = None) -> dict[str, str]:
    """``{path under feeders/: sha256}`` of every data file ``feeder`` reads: its manifest, the
    master DSS file and what it redirects to (recursively), the bus coordinates, the profile."""
    from derbench.grid.manifest import feeders_dir, load_manifest
    from derbench.grid.profiles import SOURCE

    root = feeders_dir()
    manifest = load_manifest(feeder).with_regulator(regulator)
    files = {root / f"{feeder}.toml", root / SOURCE}
    if manifest.bus_coords is not None:
        files.add(manifest.bus_coords)
    todo = [manifest.master]
    commands = list(manifest.circuit_commands)
    while todo:
        dss = todo.pop()
        if dss in files or not dss.is_file():
            continue
        files.add(dss)
        lines = dss.read_text(errors="replace").splitlines() + commands
        commands = []
        for line in lines:
            m = _REF.match(line.split("!")[0])
            if m:
                todo.append(_resolve(dss.parent, m.group(2).strip("\"'")))
    out = {}
    for f in sorted(files):
        f = Path(f)
        if f.is_file():
            out[str(f.resolve().relative_to(root.resolve()))] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def _resolve(folder: Path, name: str) -> Path:
    """``name`` in ``folder``, matched case-insensitively as OpenDSS does on Windows files."""
    p = folder / name
    if p.exists():
        return p
    low = name.lower()
    for q in folder.iterdir() if folder.is_dir() else ():
        if q.name.lower() == low:
            return q
    return p
