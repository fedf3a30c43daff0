"""``metrics.csv`` checked against the checkpoint, and rebuilt from it where it differs.

A checkpoint carries the metrics rows up to its epoch (the ``log`` hook's state:
``{"metrics_columns": [...], "metrics_rows": [[cell, ...], ...]}``, the cells exactly as the
file holds them, wall-time columns included). On resume :func:`repair_metrics` compares the
file with them: the file must be the header and those rows, byte for byte; rows past the
checkpoint are dropped silently (a run is expected to leave them), anything else (a cut row,
missing or repeated epochs, an empty file, a field that is not a number, a changed value) is
named in one line on stderr and the file is rebuilt from the checkpoint.
"""

from __future__ import annotations

import csv
import io
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from derbench.files import write_text_atomic

__all__ = ["keep_rows_up_to", "metrics_problem", "metrics_state", "render_metrics", "repair_from_checkpoint",
           "repair_metrics", "trim_scalar_files"]


def render_metrics(columns: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """The CSV text of ``rows`` under the header ``columns`` (as :class:`MetricsCSV` writes it)."""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(columns)
    writer.writerows(rows)
    return buf.getvalue()


def metrics_state(checkpoint: dict[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    """The metrics columns and rows a verified checkpoint carries; None for a checkpoint of an
    older derbench (which carried none)."""
    trainer = checkpoint.get("trainer")
    for state in trainer.values() if isinstance(trainer, dict) else ():
        if isinstance(state, dict) and "metrics_rows" in state:
            return list(state["metrics_columns"]), [list(r) for r in state["metrics_rows"]]
    return None


def metrics_problem(text: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """What is wrong with ``text`` as the metrics file of ``rows`` ("" when it is exactly them,
    or them followed by whole rows of later epochs)."""
    expected = render_metrics(columns, rows)
    if text == expected:
        return ""
    if expected.startswith(text) and text.strip():
        return f"it is cut at byte {len(text.encode())} of {len(expected.encode())}"
    if not text.strip():
        return f"it is empty ({len(text.encode())} bytes, no header)"
    try:
        parsed = list(csv.reader(io.StringIO(text)))
    except csv.Error as err:
        return f"it is not CSV ({err})"
    if parsed[0] != list(columns):
        return "its header is not the checkpoint's columns"
    body = parsed[1:]
    for k, row in enumerate(body, start=2):
        if len(row) != len(columns):
            return f"line {k} has {len(row)} of {len(columns)} fields (cut or malformed)"
        for name, cell in zip(columns, row, strict=True):
            if cell != "" and not _number(cell):
                return f"line {k}: {name} is {cell[:40]!r}, not a number"
    epochs = [row[0] for row in body]
    want = [row[0] for row in rows]
    if epochs[: len(want)] != want:
        shown = ", ".join(epochs[:8]) + (", ..." if len(epochs) > 8 else "")
        return f"it holds epochs {shown or 'none'}; the checkpoint has 1..{len(want)}"
    for row, saved in zip(body, rows, strict=False):
        if row != list(saved):
            name = next(c for c, a, b in zip(columns, row, saved, strict=True) if a != b)
            return f"epoch {row[0]}: {name} is {row[columns.index(name)]}, the checkpoint's {saved[columns.index(name)]}"
    if text.startswith(expected) and text.endswith("\n"):
        return ""  # only whole rows of later epochs: they are dropped
    return "it does not end with whole rows"


def repair_metrics(path: str | Path, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> bool:
    """Make ``path`` the metrics file of ``rows`` (see the module docstring); True when it was
    damaged (and was rebuilt, with one line on stderr saying what was wrong)."""
    path = Path(path)
    expected = render_metrics(columns, rows)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        text, problem = None, "it is missing"
    except (OSError, UnicodeDecodeError) as err:
        text, problem = None, f"it cannot be read ({getattr(err, 'strerror', None) or err})"
    else:
        problem = metrics_problem(text, columns, rows)
    if text == expected:
        return False
    write_text_atomic(path, expected)
    if problem:
        print(f"derbench: {path} did not match the checkpoint ({problem}); rebuilt it from the "
              f"checkpoint's {len(rows)} row(s)", file=sys.stderr)
    return bool(problem)


def repair_from_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> bool:
    """:func:`repair_metrics` of a finished run (no trainer to set up): from its checkpoint's
    rows; a checkpoint of an older derbench (no rows) leaves the file as it is."""
    state = metrics_state(checkpoint)
    return False if state is None else repair_metrics(path, *state)


def keep_rows_up_to(path: Path, epoch: int) -> tuple[list[str], list[list[str]]]:
    """Without the checkpoint's rows (an older derbench's): keep the file's rows of epochs up to
    ``epoch``, once each; returns the columns and those rows."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        columns = next(reader, [])
        rows = {}  # by epoch: a row repeated by an older resume counts once
        for row in reader:
            e = _int(row[0]) if row else None
            if e is not None and e <= epoch and len(row) == len(columns):
                rows[e] = row
    kept = [rows[k] for k in sorted(rows)]
    write_text_atomic(path, render_metrics(columns, kept))
    return columns, kept


def trim_scalar_files(folder: Path, epoch: int) -> None:
    """A ``CSVLogger``'s scalar files: drop the ``step,value`` lines after ``epoch`` (all of them
    at epoch 0), once per step."""
    if not folder.is_dir():
        return
    for path in sorted(folder.rglob("*.csv")):
        if epoch == 0:
            path.unlink()
            continue
        kept: dict[int, str] = {}
        for line in path.read_text().splitlines():
            step = _int(line.split(",", 1)[0])
            if step is not None and step <= epoch:
                kept[step] = line
        write_text_atomic(path, "".join(kept[k] + "\n" for k in sorted(kept)))


def _int(text: str) -> int | None:
    try:
        return int(float(text))
    except (TypeError, ValueError, OverflowError):
        return None


def _number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True
