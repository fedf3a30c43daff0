"""Issue 26: every file a run or a leaderboard writes is verified (``derbench verify``, the
manifest, the record's seal) or rebuilt (``metrics.csv`` on resume); never silently different.

The leaderboard folder here is assembled from a real (stand-in env) run and a made-up record
through the leaderboard's own writers, so these tests take seconds; the real leaderboard
end to end, with ``--rescore``, is the ``slow`` test at the bottom.
"""

import json
import shutil
import tempfile
from functools import partial
from pathlib import Path

import pytest
from algos._standin import crash_after_epoch, make_lqr_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from derbench.algos.config import paper_config, to_dict
from derbench.algos.run import train
from derbench.cli import main
from derbench.errors import DerbenchError
from derbench.files import write_json_atomic, write_text_atomic
from derbench.leaderboard import seal as seal_module
from derbench.leaderboard.records import RunRecord, load_record, reusable_record, write_record
from derbench.leaderboard.run import LEADERBOARD_FILES
from derbench.leaderboard.seal import seal_json, seal_record
from derbench.leaderboard.table import format_markdown, summarize, write_csv, write_runs_csv
from derbench.manifest import MANIFEST_NAME, RUN_MANIFEST, write_manifest

FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)
KEYS = ("vo_attack_max", "vo_attack_mean", "vo_steady_max", "vo_steady_mean",
        "vi_attack_max", "vi_attack_mean", "vi_steady_max", "vi_steady_mean")


def _cfg(**kw):
    return paper_config("ars", "imbalance", **{"epochs": 3, "env": {"episode_s": 120}, "eval_every": 1, **kw})


def _summary(reward):
    return {"reward": reward, **{k: 0.01 * (i + 1) for i, k in enumerate(KEYS)}}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A finished run folder and a leaderboard folder holding it as its one cell."""
    root = tmp_path_factory.mktemp("integrity")
    run = root / "run"
    train(_cfg(), out_dir=run, env_factory=FACTORY, progress=False)
    lb = root / "lb"
    cell = lb / "runs" / "ars_imbalance_s0"
    shutil.copytree(run, cell)
    write_json_atomic(cell / "initial.json", {"curve_reward": -50.0, "final": _summary(-60.0), "suites": {}})
    rec = RunRecord(algo="ars", task="imbalance", seed=0, feeder="ieee37", config=to_dict(_cfg().resolved()),
                    curve_epochs=[0, 1, 2, 3], curve_reward=[-50.0, -45.0, -40.0, -38.0],
                    curve_wall_s=[0.0, 0.1, 0.2, 0.3], epochs=3, train_wall_s=0.3, run_wall_s=1.0,
                    env_steps=384, final=_summary(-38.5), initial=_summary(-60.0), eval_seed=875,
                    out_dir=str(cell))
    write_record(cell / "record.json", rec)
    write_manifest(cell, RUN_MANIFEST, complete=True)
    base = _summary(-70.0)
    write_json_atomic(lb / "baseline_imbalance.json", seal_json({"feeder": "ieee37", "summary": base}))
    rows = summarize([rec], {"imbalance": base})
    write_text_atomic(lb / "leaderboard.md", format_markdown(rows))
    write_csv(rows, lb / "leaderboard.csv")
    write_runs_csv([rec], lb / "runs.csv")
    write_json_atomic(lb / "leaderboard.json", {"rows": rows})
    write_manifest(lb, [*LEADERBOARD_FILES, "baseline_imbalance.json"], complete=True)
    return run, lb


def _verify(target, capsys, *extra):
    code = main(["verify", *extra, str(target)])
    out, err = capsys.readouterr()
    return code, out, err


def test_good_folders_verify_in_one_line(folders, capsys):
    run, lb = folders
    for target, kind in ((run, "run folder"), (lb, "leaderboard folder")):
        code, out, err = _verify(target, capsys)
        assert (code, err) == (0, "")
        assert out.splitlines() == [f"{target}: {kind} ok ({out.split('(')[1].split(' ')[0]} file(s) verified)"]
    assert json.loads((run / MANIFEST_NAME).read_text())["complete"] is True


@pytest.mark.parametrize("name, damage, said", [
    ("checkpoint.pt", lambda p: p.write_bytes(p.read_bytes()[:-100]), "is corrupt, truncated"),
    ("initial.json", lambda p: p.write_text("{}"), "bytes, manifest.json says"),
    ("policy.pt", lambda p: p.unlink(), "missing (listed in manifest.json)"),
    ("metrics.csv", lambda p: p.write_bytes(p.read_bytes().replace(b"1,", b"9,", 1)),
     "it holds epochs 9, 2, 3; the checkpoint has 1..3; derbench train --resume rebuilds it"),
    (MANIFEST_NAME, lambda p: p.write_text(p.read_text().replace('"complete": true', '"complete": false')),
     "damaged: its content does not match its sha256"),
])
def test_a_damaged_run_file_is_one_line_naming_it(folders, tmp_path, capsys, name, damage, said):
    run = tmp_path / "run"
    shutil.copytree(folders[1] / "runs" / "ars_imbalance_s0", run)  # a cell: a run with its record
    damage(run / name)
    code, out, err = _verify(run, capsys)
    assert code == 1 and out == ""
    assert err.splitlines() == [err.splitlines()[0]] and err.startswith(f"{run / name}: ") and said in err


def test_a_run_killed_between_checkpoints_verifies(folders, tmp_path, monkeypatch, capsys):
    """Resumed with more epochs (config.toml rewritten) and killed after epoch 4's row, before
    its checkpoint: the folder is what the manifest says, and its extra row is allowed."""
    run = tmp_path / "run"
    shutil.copytree(folders[0], run)
    crash_after_epoch(monkeypatch, 4)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(epochs=5), out_dir=run, resume=True, env_factory=FACTORY, progress=False)
    monkeypatch.undo()
    assert json.loads((run / MANIFEST_NAME).read_text())["complete"] is False
    assert _verify(run, capsys)[0] == 0
    with (run / "metrics.csv").open("ab") as f:
        f.write(b"5,x\r\n")  # not a whole row of a later epoch
    code, _, err = _verify(run, capsys)
    assert code == 1 and err.startswith(f"{run / 'metrics.csv'}: line 6 has 2 of")


def test_verify_checks_a_scorecard_and_refuses_what_is_none(tmp_path, capsys):
    from derbench.protocol.scorecard import FORMAT, SCHEMA_VERSION, save_scorecard

    card = tmp_path / "card.json"
    save_scorecard({
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "derbench_version": "0.1.0",
        "task": {"id": "t", "feeder": "ieee37", "attack": "a", "version": 1, "env": {}},
        "split": {"name": "test", "file": "f", "sha256": "0" * 64, "episodes": 1, "complete": True},
        "engine": "opendss", "hardware": {"cpu": "c", "torch": "t", "threads": 1}, "feeder_files": {},
        "seeds": {"scenario_seeds_sha256": "0" * 64, "bootstrap": 0}, "agents": [{"spec": "none", "kind": "none"}],
        "score": {"metric": "m", "runs": [1.0], "iqm": 1.0, "ci": None, "per_episode": []},
        "kpis": {"runs": [], "none": {}},
    }, card)
    code, out, _ = _verify(card, capsys)
    assert code == 0 and out == f"{card}: scorecard ok (1 file(s) verified)\n"
    card.write_text(card.read_text().replace('"iqm": 1.0', '"iqm": 2.0'))
    code, _, err = _verify(card, capsys)
    assert code == 1 and err == f"{card}: was edited after it was written: its content does not match its sha256\n"
    card.write_text(json.dumps({"format": "derbench.scorecard", "schema_version": 1}))
    code, _, err = _verify(card, capsys)
    assert code == 1 and err.startswith(f"{card}: ") and "lacks" in err
    assert main(["verify", str(tmp_path / "nothing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def _edit_record(cell, edit, *, reseal=False):
    path = cell / "record.json"
    data = json.loads(path.read_text())
    edit(data)
    if reseal:  # an edit that recomputes every digest
        data = seal_record(data, data["seal"]["inputs"])
    path.write_text(json.dumps(data))
    return path


def test_an_edited_record_is_refused_naming_the_field(folders, tmp_path, capsys):
    lb = tmp_path / "lb"
    shutil.copytree(folders[1], lb)
    cell = lb / "runs" / "ars_imbalance_s0"
    path = _edit_record(cell, lambda d: d["final"].update(reward=-1.0))
    with pytest.raises(DerbenchError, match=r"final\.reward does not match the record's seal.*--force"):
        reusable_record(path, _cfg().resolved(), 875)
    assert reusable_record(path, _cfg().resolved(), 875, force=True) is None  # --force retrains it
    code, _, err = _verify(lb, capsys)
    assert code == 1 and err == f"{path}: final.reward does not match the record's seal (edited after it was written)\n"


def test_a_torn_record_is_damaged_not_another_run(folders, tmp_path):
    cell = tmp_path / "cell"
    shutil.copytree(folders[1] / "runs" / "ars_imbalance_s0", cell)
    path = cell / "record.json"
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(DerbenchError, match="record.json is damaged") as err:
        reusable_record(path, _cfg().resolved(), 875)
    assert "different run" not in str(err.value)


def test_a_record_is_refused_when_its_policy_changed(folders, tmp_path):
    cell = tmp_path / "cell"
    shutil.copytree(folders[1] / "runs" / "ars_imbalance_s0", cell)
    train(_cfg(seed=1), out_dir=tmp_path / "other", env_factory=FACTORY, progress=False)
    shutil.copy(tmp_path / "other" / "policy.pt", cell / "policy.pt")
    with pytest.raises(DerbenchError, match="policy.pt is not the file it was computed from"):
        load_record(cell / "record.json")


def test_a_record_of_another_version_is_shown_as_stale(folders, tmp_path, monkeypatch, capsys):
    cell = tmp_path / "cell"
    shutil.copytree(folders[1] / "runs" / "ars_imbalance_s0", cell)
    with monkeypatch.context() as m:
        m.setattr(seal_module, "_version", lambda: "0.0.1")
        _edit_record(cell, lambda d: None, reseal=True)
    rec = reusable_record(cell / "record.json", _cfg().resolved(), 875)  # reused, not refused
    assert rec.stale == "stale: derbench 0.0.1"
    md = format_markdown(summarize([rec], {}))
    assert "| imbalance | ars (stale: derbench 0.0.1) |" in md
    write_manifest(cell, RUN_MANIFEST, complete=True)
    code, out, _ = _verify(cell, capsys)
    assert code == 0 and "note: " in out and "stale: derbench 0.0.1" in out


# ----------------------------------------------------------------- damage of any kind
def _damage(data: st.DataObject, path: Path) -> None:
    raw = path.read_bytes()
    kind = data.draw(st.sampled_from(["truncate", "flip", "delete", "replace"]))
    if kind == "delete":
        path.unlink()
    elif kind == "truncate":
        path.write_bytes(raw[: data.draw(st.integers(0, max(len(raw) - 1, 0)))])
    elif kind == "flip" and raw:
        at = data.draw(st.integers(0, len(raw) - 1))
        bit = 1 << data.draw(st.integers(0, 7))
        path.write_bytes(raw[:at] + bytes([raw[at] ^ bit]) + raw[at + 1:])
    else:
        path.write_bytes(data.draw(st.binary(max_size=64)))


def _files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() and "logs" not in p.relative_to(folder).parts)


def _damage_is_caught(source: Path, data: st.DataObject, capsys) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / source.name
        shutil.copytree(source, folder)
        name = data.draw(st.sampled_from(_files(folder)))
        before = (folder / name).read_bytes()
        _damage(data, folder / name)
        code, out, err = _verify(folder, capsys)
        if (folder / name).is_file() and (folder / name).read_bytes() == before:
            assert code == 0, err  # no damage: nothing to say
            return
        assert code == 1 and out == ""
        lines = err.splitlines()
        assert lines[0] == f"{folder / name}: {lines[0].split(': ', 1)[1]}"  # the damaged file, first
        assert len(lines) == 1, err  # one damage, one line
        if name == "metrics.csv":  # and resume rebuilds it
            train(_cfg(), out_dir=folder, resume=True, env_factory=FACTORY, progress=False)
            capsys.readouterr()
            assert (folder / name).read_bytes() == before


_HEALTH = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
_FEW = settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=_HEALTH)  # not flaky
_MANY = settings(max_examples=200, deadline=None, suppress_health_check=_HEALTH)  # new damage each time


@_FEW
@given(data=st.data())
def test_any_damage_to_a_run_folder_is_refused_or_rebuilt(folders, capsys, data):
    _damage_is_caught(folders[0], data, capsys)


@_FEW
@given(data=st.data())
def test_any_damage_to_a_leaderboard_folder_is_refused(folders, capsys, data):
    _damage_is_caught(folders[1], data, capsys)


@pytest.mark.slow
@_MANY
@given(data=st.data(), which=st.sampled_from([0, 1]))
def test_any_damage_many_examples(folders, capsys, data, which):
    _damage_is_caught(folders[which], data, capsys)


# ------------------------------------------------------------- the real leaderboard, slow
@pytest.mark.slow  # ~7 min under load: a tiny leaderboard (one cell) and its rescoring
def test_a_real_leaderboard_verifies_and_rescore_catches_a_resealed_edit(tmp_path, capsys):
    from leaderboard.test_cli import TINY

    out = tmp_path / "lb"
    assert main(["leaderboard", *TINY, "--out", str(out)]) == 0
    capsys.readouterr()
    code, stdout, _ = _verify(out, capsys)
    assert code == 0 and "leaderboard folder ok" in stdout
    cell = out / "runs" / "adam-ars_oscillation_s0"
    reward = json.loads((cell / "record.json").read_text())["final"]["reward"]
    _edit_record(cell, lambda d: d["final"].update(reward=-1.0))
    assert main(["leaderboard", *TINY, "--out", str(out)]) == 2  # refused: never in a table
    err = capsys.readouterr().err
    assert "final.reward does not match the record's seal" in err and len(err.splitlines()) == 1
    _edit_record(cell, lambda d: None, reseal=True)  # the digests recomputed over the edit
    write_manifest(cell, RUN_MANIFEST, complete=True)
    assert _verify(out, capsys)[0] == 0  # the seals cannot tell...
    code, _, err = _verify(out, capsys, "--rescore")  # ...the scoring can
    assert code == 1 and f"final.reward is -1.0 in the record, {reward!r} rescored" in err
