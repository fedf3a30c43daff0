"""The plot commands write PNGs of the expected pixel size, headless (Agg)."""

import csv

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from derbench.cli import main  # noqa: E402
from derbench.viz.plots import (  # noqa: E402
    DPI,
    EPISODE_COLUMN_IN,
    TRAINING_PANEL_IN,
    aggregate,
    plot_episode,
    read_metrics,
    run_group,
)


def _png_size(path):
    import matplotlib.image as mpimg

    h, w = mpimg.imread(path).shape[:2]
    return w, h


def test_episode_figure_from_traces(recorded, tmp_path):
    res, _ = recorded
    out = plot_episode(res.traces, tmp_path / "ep.png", title="test")
    assert _png_size(out) == (2 * EPISODE_COLUMN_IN[0] * DPI, EPISODE_COLUMN_IN[1] * DPI)


def test_cli_plot_episode_from_a_saved_recording(recorded, tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    _, rrd = recorded
    out = tmp_path / "figs" / "ep.png"
    assert main(["plot", "episode", "--rrd", str(rrd), "--out", str(out)]) == 0
    assert _png_size(out) == (2 * EPISODE_COLUMN_IN[0] * DPI, EPISODE_COLUMN_IN[1] * DPI)


def test_cli_plot_episode_runs_the_episode(tmp_path):
    out = tmp_path / "one.png"
    assert main(["plot", "episode", "--task", "imbalance", "--attack", "0.2", "--episode-s", "30",
                 "--out", str(out)]) == 0
    assert _png_size(out) == (EPISODE_COLUMN_IN[0] * DPI, EPISODE_COLUMN_IN[1] * DPI)


def _write_run(folder, algo, seed, rewards, *, eval_every=2):
    folder.mkdir(parents=True)
    (folder / "config.toml").write_text(f'algo = "{algo}"\ntask = "imbalance"\nseed = {seed}\n')
    cols = ["epoch", "train/reward", "eval/reward", "eval/vo_max", "eval/vi_max", "time/epoch_s", "time/env_steps"]
    with (folder / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for e, r in enumerate(rewards, start=1):
            ev = r + 1 if e % eval_every == 0 else ""
            w.writerow({"epoch": e, "train/reward": r, "eval/reward": ev, "eval/vo_max": "", "eval/vi_max": "",
                        "time/epoch_s": 1.0, "time/env_steps": 96 * e})


def test_cli_plot_training_mean_std_over_seeds(tmp_path):
    runs = []
    for algo in ("adam-ars", "ars"):
        for seed in range(3):
            d = tmp_path / f"{algo}_s{seed}"
            _write_run(d, algo, seed, list(np.linspace(-100, -20, 10) + seed))
            runs.append(str(d))
    out = tmp_path / "training.png"
    assert main(["plot", "training", *runs, "--out", str(out)]) == 0
    assert _png_size(out) == (TRAINING_PANEL_IN[0] * DPI, 2 * TRAINING_PANEL_IN[1] * DPI)  # train + eval
    out1 = tmp_path / "one.png"
    assert main(["plot", "training", *runs, "--metric", "train/reward", "--out", str(out1)]) == 0
    assert _png_size(out1) == (TRAINING_PANEL_IN[0] * DPI, TRAINING_PANEL_IN[1] * DPI)


def test_read_metrics_and_grouping(tmp_path):
    d = tmp_path / "ppo_seed4"
    _write_run(d, "ppo", 4, [-5.0, -4.0, -3.0, -2.0])
    m = read_metrics(d)
    np.testing.assert_array_equal(m["train/reward"][0], [1, 2, 3, 4])
    np.testing.assert_array_equal(m["eval/reward"][0], [2, 4])  # empty cells are skipped
    assert "eval/vo_max" not in m
    assert run_group(d) == "ppo" and run_group(d, "name") == "ppo" and run_group(d, "dir") == "ppo_seed4"
    # the CSVLogger layout: logs/scalars/<metric>.csv with step,value lines
    c = tmp_path / "csvlogger_run"
    (c / "logs" / "scalars" / "train").mkdir(parents=True)
    (c / "logs" / "scalars" / "train" / "reward.csv").write_text("1,-3.0\n2,-2.5\n")
    np.testing.assert_array_equal(read_metrics(c)["train/reward"][1], [-3.0, -2.5])
    epochs, mean, std, n = aggregate([(np.array([1, 2]), np.array([1.0, 3.0])), (np.array([2, 3]), np.array([5.0, 7.0]))])
    np.testing.assert_array_equal(epochs, [1, 2, 3])
    np.testing.assert_allclose(mean, [1.0, 4.0, 7.0])
    np.testing.assert_allclose(std, [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(n, [1, 2, 1])


@pytest.mark.parametrize("args, match", [
    (["training", "/no/such/run"], "does not exist"),
    (["training", "RUN", "--metric", "eval/nothing"], "no run logged eval/nothing"),
    (["training", "RUN", "--out", "fig.jpg"], "use a .png"),
    (["episode", "--rrd", "/no/such.rrd"], "cannot read"),
])
def test_bad_input(args, match, tmp_path, capsys):
    run = tmp_path / "r"
    _write_run(run, "ars", 0, [-1.0, -0.5])
    args = [str(run) if a == "RUN" else a for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x.png")]
    assert main(["plot", *args]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
