"""The seal of a leaderboard record: digests of its fields and of what it was computed from.

``record["seal"]`` holds the derbench version that wrote it, the sha256 of its *inputs* (the
cell's ``policy.pt``, ``config.toml`` and ``metrics.csv``, and the feeder's data files), a
short digest of every field (of every entry, for a field that is an object, so that an
edit is named as ``final.reward``) and a sha256 over all of it. :func:`check_seal` refuses a
record whose fields, seal or inputs do not match, in one line; an edit that recomputes every
digest is what ``derbench verify --rescore`` is for (it scores the policy again).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from derbench.errors import DerbenchError
from derbench.manifest import file_sha256

__all__ = ["INPUT_FILES", "check_seal", "field_digests", "is_sealed", "record_inputs", "seal_json",
           "seal_record"]

#: The cell's files a record's numbers were computed from.
INPUT_FILES = ("policy.pt", "config.toml", "metrics.csv")


def _strict(value: Any) -> Any:
    """``value`` as written by :func:`derbench.files.write_json_atomic` (NaN, inf: null)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(v) for v in value]
    return value


def _digest(value: Any, size: int = 64) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"))  # (a NaN read back: an edit)
    return hashlib.sha256(text.encode()).hexdigest()[:size]


def field_digests(body: dict) -> dict:
    """A 16-hex digest per field, per entry for an object field."""
    return {k: ({s: _digest(w, 16) for s, w in v.items()} if isinstance(v, dict) else _digest(v, 16))
            for k, v in body.items() if k != "seal"}


def _version() -> str:
    from derbench.protocol.scorecard import package_version

    return package_version()


def record_inputs(folder: Path, feeder: str) -> dict[str, str]:
    """The sha256 of the cell's :data:`INPUT_FILES` present in ``folder`` and of the feeder's
    data files (:func:`derbench.protocol.scorecard.feeder_files`)."""
    from derbench.protocol.scorecard import feeder_files

    inputs = {name: file_sha256(folder / name) for name in INPUT_FILES if (folder / name).is_file()}
    try:
        inputs["feeder_files"] = _digest(feeder_files(feeder))
    except (DerbenchError, OSError, ValueError, KeyError):
        pass  # a feeder without data files (a stand-in): nothing to pin
    return inputs


def seal_record(data: dict, inputs: dict[str, str]) -> dict:
    """``data`` (a record's JSON) with its ``"seal"``."""
    body = _strict({k: v for k, v in data.items() if k != "seal"})
    seal = {"derbench_version": _version(), "inputs": dict(inputs), "fields": field_digests(body)}
    return {**body, "seal": {**seal, "sha256": _digest({"record": body, **seal})}}


def check_seal(path: Path, data: dict) -> str:
    """Raise DerbenchError (one line) when the record ``data`` read from ``path`` is not what
    was written or its inputs changed; return "" or, for a record of another derbench version,
    ``"stale: derbench X"``."""
    seal = data.get("seal")
    if seal is None:
        return "stale: unsealed (written before records were sealed)"
    if not isinstance(seal, dict) or not isinstance(seal.get("fields"), dict) \
            or not isinstance(seal.get("inputs"), dict):
        raise DerbenchError(f"{path} is damaged (its seal is malformed)")
    body = {k: v for k, v in data.items() if k != "seal"}
    field = _changed_field(field_digests(body), seal["fields"])
    if field:
        raise DerbenchError(f"{path}: {field} does not match the record's seal (edited after it was written)")
    rest = {k: seal.get(k) for k in ("derbench_version", "inputs", "fields")}
    if seal.get("sha256") != _digest({"record": body, **rest}):
        raise DerbenchError(f"{path}: its seal does not match its sha256 (edited after it was written)")
    feeder = body.get("feeder")
    now = record_inputs(path.parent, feeder if isinstance(feeder, str) else "")
    version = seal.get("derbench_version")
    stale = "" if version == _version() else f"stale: derbench {version}"
    for name, digest in seal["inputs"].items():
        if name == "feeder_files" and stale and now.get(name) != digest:
            stale += ", its feeder's data files since changed"  # shipped with the code
        elif name not in now:
            raise DerbenchError(f"{path}: {name}, which it was computed from, is missing")
        elif now[name] != digest:
            raise DerbenchError(f"{path}: {name} is not the file it was computed from (its sha256 differs)")
    return stale


def seal_json(data: dict) -> dict:
    """``data`` with ``"sha256"``: the digest of its other fields (a cached baseline)."""
    body = _strict({k: v for k, v in data.items() if k != "sha256"})
    return {**body, "sha256": _digest(body)}


def is_sealed(data: dict) -> bool:
    """Whether ``data`` carries the ``"sha256"`` of :func:`seal_json` over its other fields."""
    return data.get("sha256") == _digest({k: v for k, v in data.items() if k != "sha256"})


def _changed_field(now: dict, sealed: dict) -> str:
    """The first field (``name`` or ``name.entry``) whose digest differs; "" when none does."""
    for key in sorted(set(now) | set(sealed)):
        a, b = now.get(key), sealed.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            for sub in sorted(set(a) | set(b)):
                if a.get(sub) != b.get(sub):
                    return f"{key}.{sub}" + (" (added)" if sub not in b else " (removed)" if sub not in a else "")
        elif a != b:
            return key + (" (added)" if key not in sealed else " (removed)" if key not in now else "")
    return ""
