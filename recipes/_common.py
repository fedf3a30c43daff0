"""The recipes' plumbing: a command line from an ``Args`` dataclass, and the run folder.

:func:`parse_args` makes one ``--field-name`` option per field of a recipe's frozen ``Args``
dataclass, typed by its annotation (:func:`derbench.typed.parse_string`) and with the
docstring under the field as its help; a ``set`` field becomes the repeatable
``--set FIELD=VALUE``. :func:`run_folder` refuses
a folder that holds results unless ``--force`` (:func:`derbench.rundir.guard_results`), and
:func:`main` turns a bad value into one error line.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import sys
import typing
from collections.abc import Callable
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.rundir import guard_results, prepare_folder
from derbench.typed import parse_string


def main(run: Callable, cls: type, doc: str | None) -> int:
    """``run(parse_args(cls, doc))``; a config or folder error is one line and exit status 2."""
    args = parse_args(cls, doc)
    try:
        return run(args)
    except (DerbenchError, ValueError, OSError) as err:
        print(f"{Path(sys.argv[0]).name}: error: {err}", file=sys.stderr)
        return 2


def run_folder(path: str | Path, *, force: bool) -> Path:
    """The run folder, created; one holding results is refused unless ``force`` clears them."""
    folder = prepare_folder(path)
    guard_results(folder, force=force)
    return folder


def parse_args(cls: type, doc: str | None = None, argv: list[str] | None = None):
    """``cls(**options)`` from the command line (``argv``, default ``sys.argv[1:]``)."""
    hints = typing.get_type_hints(cls)
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {a.target.id: b.value.value for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr)}
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(cls):
        if f.name == "set":
            kw = dict(action="append", default=[], metavar="FIELD=VALUE")
        elif hints[f.name] is bool:
            kw = dict(action="store_true")
        else:
            kw = dict(default=f.default, type=_parser(f.name, hints[f.name]))
            if typing.get_origin(hints[f.name]) is typing.Literal:
                kw["choices"] = typing.get_args(hints[f.name])
        parser.add_argument("--" + f.name.replace("_", "-"), help=docs.get(f.name), **kw)
    ns = vars(parser.parse_args(argv))
    return cls(**{**ns, "set": tuple(ns["set"])} if "set" in ns else ns)


def _parser(name: str, tp: typing.Any):
    def parse(raw: str) -> typing.Any:
        try:
            return parse_string(name, raw, tp)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    parse.__name__ = name
    return parse
