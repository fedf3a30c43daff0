"""The command line's manners: a fast ``--help`` (no torch, no torchrl), every option's default
in its help, plain-text descriptions, ``python -m derbench``, ``derbench info``, feeder names
in any case, and an ``--out`` under a file named as such."""

import argparse
import json
import re
import subprocess
import sys

import pytest

import derbench
from derbench.cli import build_parser, main
from derbench.files import check_writable, file_in_the_way
from derbench.rundir import prepare_folder

HEAVY = ("torch", "torchrl", "tensordict")
PENDING: set[tuple[str, ...]] = set()  # commands whose help is not held to this yet


def _commands(parser: argparse.ArgumentParser, prefix=()):
    """``(name, parser)`` of every (sub-)command."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _commands(sub, (*prefix, name))


def test_help_imports_neither_torch_nor_torchrl():
    code = ("import sys\nfrom derbench.cli import build_parser, main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "p = build_parser()\n"
            "for a in p._actions:\n"
            "    for sub in getattr(a, 'choices', None) or {}:\n"
            "        try:\n            main([sub, '--help'])\n        except SystemExit:\n            pass\n"
            f"print('HEAVY', [m for m in {HEAVY!r} if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[-1] == "HEAVY []"
    assert "derbench evaluate" in out.stdout and "derbench info" in out.stdout


def test_python_dash_m_derbench_is_the_command():
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "derbench", "--help"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.startswith("usage: derbench")
    imported = {line.split("|")[-1].strip() for line in out.stderr.splitlines() if line.startswith("import time:")}
    assert not imported & set(HEAVY)


def test_every_option_shows_its_default_and_descriptions_are_plain_text():
    commands = dict(_commands(build_parser()))
    assert {("evaluate",), ("view",), ("info",), ("plot", "episode"), ("demo",)} <= set(commands)
    for name, parser in commands.items():
        text = parser.format_help()
        if name not in PENDING:
            assert parser.description, f"derbench {' '.join(name)} has no description"
            assert "``" not in text and not re.search(r":[a-z]+:`", text), name  # no reStructuredText
            # a docs/*.md pointer says whose docs (the wheel holds none)
            assert all(re.search(r"project's\s+$", text[: m.start()]) for m in re.finditer(r"docs/\w", text)), name
        formatter = parser._get_formatter()
        for action in parser._actions:
            if (not action.option_strings or action.nargs == 0 or action.required
                    or action.help == argparse.SUPPRESS):
                continue
            shown = formatter._get_help_string(action).lower()
            assert "default" in shown or "required" in shown, (name, action.option_strings)


def test_feeder_names_are_case_insensitive_on_the_command_line(capsys):
    args = build_parser().parse_args(["evaluate", "--feeder", "IEEE37"])
    assert args.feeder == "ieee37"
    assert build_parser().parse_args(["train", "--feeder", "Ieee13"]).feeder == "ieee13"
    with pytest.raises(SystemExit) as err:
        build_parser().parse_args(["evaluate", "--feeder", "ieee999"])
    assert err.value.code == 2
    line = capsys.readouterr().err.strip()
    assert "unknown feeder 'ieee999'; available:" in line and "ieee37" in line and "\n" not in line


def test_info_prints_the_versions_that_decide_a_result(capsys):
    assert main(["info", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("derbench", "torch", "torchrl", "tensordict", "opendssdirect.py", "dss_python", "dss_c_api",
                "python", "cpu", "cpu_capability", "engines"):
        assert report[key] and report[key] != "not installed", key
    assert report["derbench"] == derbench.__version__
    assert "opendss" in report["engines"] and "torch" in report["engines"]
    assert main(["info"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(report) and lines[0].split() == ["derbench", derbench.__version__]


def test_an_out_under_a_regular_file_names_that_file(tmp_path, capsys):
    blocker = tmp_path / "results"
    blocker.write_text("")
    assert file_in_the_way(blocker / "a" / "b") == blocker and file_in_the_way(tmp_path / "x") is None
    with pytest.raises(PermissionError, match=f"{blocker} is a file, not a folder"):
        check_writable(blocker / "sub" / "r.json")
    with pytest.raises(Exception, match=f"cannot create the folder: {blocker} is a file"):
        prepare_folder(blocker / "run")
    assert main(["evaluate", "--episodes", "1", "--out", str(blocker / "sub" / "r.json")]) == 2
    assert f"{blocker} is a file, not a folder" in capsys.readouterr().err


def test_the_package_exports_resolve_lazily():
    for name in ("make_env", "EnvConfig", "FeederEnv", "Scenario", "__version__"):
        assert getattr(derbench, name) is not None
    assert {"make_env", "EnvConfig", "FeederEnv", "Scenario"} <= set(dir(derbench))
    from derbench.algos import load_policy, train  # noqa: F401
    from derbench.leaderboard import BUDGETS, EVAL_SEED, run_leaderboard, scores  # noqa: F401

    assert callable(scores)  # the function, not its module
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        derbench.nope  # noqa: B018
