"""The README's main job (``derbench demo``) runs end to end and writes what it promises."""

import json

from derbench.cli import main


def test_demo_trains_evaluates_and_records(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--epochs", "1", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "no defence" in printed and "Adam-ARS" in printed and f"rerun {out / 'episode.rrd'}" in printed
    results = json.loads((out / "results.json").read_text())
    assert results["no_defence"]["episodes"] == 8 and results["adam_ars"]["episodes"] == 8
    assert (out / "episode.rrd").stat().st_size > 10_000
    assert (out / "episode.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "run" / "policy.pt").is_file()


def test_train_can_log_to_rerun(tmp_path, capsys):
    from derbench.viz import read_rrd

    out = tmp_path / "run"
    assert main(["train", "--algo", "adam-ars", "--task", "oscillation", "--epochs", "1", "--out", str(out),
                 "--logger", "rerun", "--no-progress", "--set", "eval_every=1"]) == 0
    entities = read_rrd(out / "train_run.rrd")
    for name in ("train/reward", "eval/reward", "eval/vo_max", "time/epoch_s"):
        assert f"/train_run/{name}" in entities
    assert main(["train", "--algo", "adam-ars", "--task", "oscillation", "--epochs", "1",
                 "--out", str(tmp_path / "x"), "--spawn"]) == 2
    assert "--logger rerun" in capsys.readouterr().err
