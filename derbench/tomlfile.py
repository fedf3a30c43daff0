"""TOML files in and out: :func:`read_toml` (one DerbenchError for any file it cannot use) and
:func:`dumps` (plain values and one level of tables, what run configs hold)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from derbench.errors import DerbenchError

__all__ = ["dumps", "read_toml"]


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML file; a missing, unreadable or invalid file is one DerbenchError."""
    path = Path(path)
    if path.is_dir():
        raise DerbenchError(f"{path} is a folder, not a TOML file")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise DerbenchError(f"cannot read {path}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise DerbenchError(f"{path} is not a text file") from None
    except tomllib.TOMLDecodeError as err:
        raise DerbenchError(f"{path}: not valid TOML: {str(err).splitlines()[0]}") from None


def dumps(data: dict[str, Any], *, header: str = "") -> str:
    """``data`` as a TOML document: its values, then each non-empty dict value as a ``[table]``.
    ``None`` values are left out (TOML has no null); keys must be bare (letters, digits, _ -)."""
    lines = [f"# {header}"] if header else []
    lines += [f"{k} = {_value(v)}" for k, v in data.items() if v is not None and not isinstance(v, dict)]
    for name, table in data.items():
        if isinstance(table, dict) and table:
            lines += ["", f"[{name}]", *(f"{k} = {_value(v)}" for k, v in table.items() if v is not None)]
    return "\n".join(lines) + "\n"


def _char(c: str) -> str:
    if c in '"\\':
        return "\\" + c
    if ord(c) < 0x20 or ord(c) == 0x7F:
        return f"\\u{ord(c):04x}"
    return c


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):  # a TOML basic string: escape quotes, backslashes, controls
        return '"' + "".join(_char(c) for c in value) + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")  # pragma: no cover
