"""The written-out recipes (recipes/adam_ars.py, ars.py, ppo.py, sac.py) give ``derbench train``'s numbers.

Each recipe runs as ``__main__`` (runpy, as ``python recipes/X.py`` would; in this process to
save the imports' seconds) for two small epochs on the torch backend (the second epoch
rolls out with the normaliser / weights the first one updated; one evaluation, at the end); ``derbench.algos.run.train``
then trains the same config in TorchRL's Trainer, and the two runs' config.toml, metrics.csv
(every column but the wall time) and policy.pt must agree.
"""

import csv
import dataclasses
import importlib.util
import math
import runpy
import sys
from pathlib import Path

import pytest
import torch

from derbench.algos.checkpoint import load_policy
from derbench.algos.config import apply_overrides, load_toml, paper_config, to_dict
from derbench.algos.run import train

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
ARS_SMALL = ["directions=2", "top_directions=1"]
CASES = [
    ("adam_ars.py", "adam-ars", ARS_SMALL),
    ("ars.py", "ars", ARS_SMALL),
    ("ppo.py", "ppo", ["episodes_per_epoch=2", "minibatch_size=16", "update_epochs=2"]),
    ("sac.py", "sac", ["episodes_per_epoch=2", "updates_per_epoch=3", "batch_size=16",
                       "buffer_size=200", "hidden=16,16"]),
]
IDS = [c[1] for c in CASES]


def _rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or []), list(reader)


def _load_recipe(script: str):
    spec = importlib.util.spec_from_file_location(f"_recipe_{Path(script).stem}", RECIPES / script)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # inspect.getsource(Args) looks the module up there
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path[:] = [p for p in sys.path if p != str(RECIPES)]
    return module


# one algorithm in the default run (the contract), the others slow (~20 s each quiet)
MATCH_CASES = [pytest.param(*c, id=c[1], marks=() if c[1] == "adam-ars" else pytest.mark.slow) for c in CASES]


@pytest.mark.parametrize("script,algo,sets", MATCH_CASES)
def test_recipe_matches_derbench_train(tmp_path, monkeypatch, capsys, script, algo, sets):
    recipe_out, train_out = tmp_path / "recipe", tmp_path / "train"
    argv = [script, "--task", "oscillation", "--epochs", "2", "--backend", "torch",
            "--eval-every", "2", "--eval-episodes", "1", "--out", str(recipe_out)]
    for s in sets:
        argv += ["--set", s]
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the recipe puts recipes/ on it
    threads = torch.get_num_threads()
    try:
        with pytest.raises(SystemExit) as exc:
            runpy.run_path(str(RECIPES / script), run_name="__main__")
        assert exc.value.code == 0
        assert "epoch 2/2" in capsys.readouterr().out

        cfg = apply_overrides(paper_config(algo, "oscillation", epochs=2, backend="torch",
                                           eval_every=2, eval_episodes=1), sets)
        assert to_dict(load_toml(recipe_out / "config.toml")) == to_dict(cfg)
        torch.set_num_threads(1)  # as the recipe and the CLI
        train(cfg, out_dir=train_out, progress=False)
    finally:
        torch.set_num_threads(threads)

    columns, got = _rows(recipe_out / "metrics.csv")
    want_columns, want = _rows(train_out / "metrics.csv")
    assert columns == want_columns
    assert [r["epoch"] for r in got] == ["1", "2"] == [r["epoch"] for r in want]
    for mine, theirs in zip(got, want, strict=True):
        for col in columns:
            if col == "time/epoch_s":
                assert float(mine[col]) > 0
            elif col.startswith("loss/"):  # averaged over the steps; exact here, allowed to drift
                assert math.isclose(float(mine[col]), float(theirs[col]), rel_tol=1e-5), col
            else:  # train/, eval/, time/env_steps: the same digits
                assert mine[col] == theirs[col], col
    assert {"train/reward", "eval/reward"} <= set(columns)
    assert got[0]["eval/reward"] == "" and got[1]["eval/reward"]  # evaluated at the last epoch only

    a, meta_a = load_policy(recipe_out / "policy.pt")
    b, meta_b = load_policy(train_out / "policy.pt")
    assert meta_a == meta_b and meta_a["epoch"] == 2
    sa, sb = a.module.state_dict(), b.module.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(v.abs().sum() > 0 for k, v in sa.items() if k.startswith("net."))  # it learned


@pytest.mark.parametrize("script", [c[0] for c in CASES], ids=IDS)
def test_recipe_is_short_and_its_arguments_document_themselves(script, capsys):
    assert len((RECIPES / script).read_text().splitlines()) <= 200
    module = _load_recipe(script)
    parse_args = _common().parse_args
    args = parse_args(module.Args, module.__doc__, ["--task", "imbalance", "--seed", "3",
                                                           "--set", "noise=0.02", "--set", "hidden=8,8"])
    assert args == module.Args(task="imbalance", seed=3, set=("noise=0.02", "hidden=8,8"))
    assert args.feeder == "ieee37" and args.epochs is None and args.backend == "auto"
    with pytest.raises(SystemExit):
        parse_args(module.Args, module.__doc__, ["--help"])
    help_text = capsys.readouterr().out
    for field in dataclasses.fields(module.Args):
        assert f"--{field.name.replace('_', '-')}" in help_text
    assert help_text.count("\n  --") == len(dataclasses.fields(module.Args))  # each with its help
    with pytest.raises(SystemExit):
        parse_args(module.Args, None, ["--task", "flicker"])
    assert "expects 'oscillation' | 'imbalance', got 'flicker'" in capsys.readouterr().err


def _common():
    sys.path.insert(0, str(RECIPES))
    import _common

    return _common


def test_a_folder_with_results_is_refused_and_a_bad_field_is_one_line(tmp_path, capsys, monkeypatch):
    (tmp_path / "metrics.csv").write_text("epoch\n1\n")
    module = _load_recipe("ars.py")
    monkeypatch.setattr(sys, "argv", ["ars.py", "--out", str(tmp_path)])
    assert _common().main(module.train, module.Args, None) == 2
    assert "already holds a run" in capsys.readouterr().err and (tmp_path / "metrics.csv").exists()
    monkeypatch.setattr(sys, "argv", ["ars.py", "--out", str(tmp_path / "new"), "--set", "nosie=1"])
    assert _common().main(module.train, module.Args, None) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did you mean 'noise'" in err


def test_the_deployed_ippo_recipe_runs_a_tiny_budget(tmp_path, monkeypatch, capsys):
    out = tmp_path / "ippo"
    monkeypatch.setattr(sys, "argv", ["ippo_deployed.py", "--epochs", "2", "--envs", "2",
                                      "--episode-s", "150", "--backend", "opendss", "--out", str(out)])
    monkeypatch.setattr(sys, "path", list(sys.path))  # the recipe puts recipes/ on it
    threads = torch.get_num_threads()
    try:
        with pytest.raises(SystemExit) as exc:
            runpy.run_path(str(RECIPES / "ippo_deployed.py"), run_name="__main__")
    finally:
        torch.set_num_threads(threads)
    assert exc.value.code == 0
    printed = capsys.readouterr().out
    assert "epoch 2/2" in printed and "agents 15" in printed  # IEEE 13: one agent per inverter
    columns, rows = _rows(out / "metrics.csv")
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert [r["time/env_steps"] for r in rows] == ["10.0", "20.0"]  # 2 episodes of 5 decisions
    assert all(math.isfinite(float(r[c])) for r in rows for c in ("train/reward", "loss/objective"))
    saved = torch.load(out / "policy.pt", weights_only=False)
    assert saved["n_agents"] == 15
    weights = [v for k, v in saved["actor"].items() if k.endswith("weight")]
    # share_params: one MLP for all agents (9 inputs -> 32 -> 32 -> 6: loc and scale of 3 offsets)
    assert [tuple(w.shape) for w in weights] == [(32, 9), (32, 32), (6, 32)]
