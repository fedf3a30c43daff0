"""A folder's ``manifest.json``: the files a run (or a leaderboard) wrote, with their sha256.

:func:`write_manifest` lists the named files present in a folder with their size and
sha256, sealed with a sha256 of its own content, and writes it atomically whenever the run
writes its files (each checkpoint, a cell's record, a leaderboard's tables).
:func:`check_manifest` returns one line per file that is missing or is not what was written.

A run between checkpoints appends rows to ``metrics.csv``: while the manifest says the run
is not ``complete``, such a file is good when its first ``bytes`` match the digest (the rows
past the checkpoint are dropped on resume). The external loggers' files (``logs/``,
TensorBoard, MLflow, W&B) are not listed.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

from derbench.files import write_json_atomic

__all__ = ["APPEND_ONLY", "MANIFEST_NAME", "RUN_MANIFEST", "check_manifest", "file_sha256", "read_manifest",
           "write_manifest"]

MANIFEST_NAME = "manifest.json"
FORMAT = "derbench.manifest"
VERSION = 1
#: The files of a run folder (a leaderboard cell's too) that its manifest lists.
RUN_MANIFEST = ("config.toml", "metrics.csv", "checkpoint.pt", "policy.pt", "initial.json", "record.json")
#: Files that grow between checkpoints (rows of later epochs).
APPEND_ONLY = ("metrics.csv",)


def file_sha256(path: str | os.PathLike, limit: int | None = None) -> str:
    """The sha256 of ``path``'s bytes (its first ``limit`` bytes when given)."""
    h = hashlib.sha256()
    left = limit
    with open(path, "rb") as f:
        while left is None or left > 0:
            chunk = f.read(1 << 20 if left is None else min(1 << 20, left))
            if not chunk:
                break
            h.update(chunk)
            if left is not None:
                left -= len(chunk)
    return h.hexdigest()


def _seal(body: dict) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write_manifest(folder: str | os.PathLike, names: Iterable[str], *, complete: bool) -> Path:
    """List the files of ``names`` present in ``folder`` in its ``manifest.json``, atomically."""
    folder = Path(folder)
    files = {}
    for name in names:
        path = folder / name
        if path.is_file():
            files[name] = {"bytes": path.stat().st_size, "sha256": file_sha256(path)}
    body = {"format": FORMAT, "version": VERSION, "complete": bool(complete), "files": files}
    return write_json_atomic(folder / MANIFEST_NAME, {**body, "sha256": _seal(body)})


def read_manifest(folder: str | os.PathLike) -> dict:
    """The verified manifest of ``folder``; a missing, torn or edited one raises ValueError
    (one line)."""
    path = Path(folder) / MANIFEST_NAME
    if not path.is_file():
        raise ValueError("missing (a folder of an older derbench, or not a derbench folder)")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"damaged: not readable JSON ({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError("damaged: not a derbench manifest")
    body = {k: v for k, v in data.items() if k != "sha256"}
    if data.get("sha256") != _seal(body):
        raise ValueError("damaged: its content does not match its sha256")
    if data.get("version") != VERSION or not isinstance(data.get("files"), dict):
        raise ValueError(f"unsupported manifest version {data.get('version')!r}")
    return data


def check_manifest(folder: str | os.PathLike, manifest: dict) -> list[tuple[str, str]]:
    """``(file, what is wrong)`` for each file of ``manifest`` that is not what was written."""
    folder = Path(folder)
    bad = []
    for name, entry in sorted(manifest["files"].items()):
        path = folder / name
        try:
            size, digest = int(entry["bytes"]), str(entry["sha256"])
        except (KeyError, TypeError, ValueError):
            bad.append((name, f"its entry in {MANIFEST_NAME} is malformed"))
            continue
        if not path.is_file():
            bad.append((name, f"missing (listed in {MANIFEST_NAME})"))
            continue
        actual = path.stat().st_size
        grows = name in APPEND_ONLY and not manifest.get("complete") and actual > size
        if actual < size or (actual > size and not grows):
            bad.append((name, f"{actual} bytes, {MANIFEST_NAME} says {size}"))
        elif file_sha256(path, size if grows else None) != digest:
            bad.append((name, f"its content does not match its sha256 in {MANIFEST_NAME}"))
    return bad
