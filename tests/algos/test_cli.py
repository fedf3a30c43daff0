import csv
from functools import partial
from pathlib import Path

import pytest

from derbench.algos import run as train_module
from derbench.algos.config import CONFIG_DIR, load_toml
from derbench.cli import main

from ._standin import make_lqr_env

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
SMALL = ["--set", "env.episode_s=90", "--set", "eval_episodes=2", "--no-progress"]


@pytest.fixture(autouse=True)
def standin_feeder(monkeypatch):
    """Train on the LQR stand-in instead of the feeder env."""
    factory = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
    monkeypatch.setattr(train_module, "feeder_env_factory", lambda cfg, device="cpu": factory)


def _epochs(path):
    with open(path, newline="") as f:
        return [int(row["epoch"]) for row in csv.DictReader(f)]


class TestTrainCommand:
    def test_train_then_resume(self, tmp_path, capsys):
        out = tmp_path / "run"
        args = [
            "train",
            "--algo",
            "adam-ars",
            "--task",
            "imbalance",
            "--epochs",
            "2",
            "--seed",
            "3",
            "--out",
            str(out),
        ]
        assert main(args + SMALL + ["--set", "eval_every=1"]) == 0
        for name in ("policy.pt", "metrics.csv", "config.toml", "checkpoint.pt"):
            assert (out / name).is_file()
        cfg = load_toml(out / "config.toml")
        assert (
            cfg.algo == "adam-ars"
            and cfg.seed == 3
            and cfg.directions == 16
            and cfg.episode_steps == 3
        )
        assert "2 epochs done" in capsys.readouterr().out
        assert main(["train", "--resume", str(out), "--epochs", "3", "--no-progress"]) == 0
        assert _epochs(out / "metrics.csv") == [1, 2, 3]
        assert load_toml(out / "config.toml").epochs == 3

    @pytest.mark.parametrize(
        "extra,match",
        [
            (["--set", "directions=0"], "directions must be positive"),
            (["--set", "top_directions=17"], "top_directions must be in 1..directions=16"),
            (["--set", "nosie=0.1"], "did you mean 'noise'"),
            (["--set", "noise=big"], "'noise' expects float"),
            (["--set", "env.s_uu=1"], "unknown env field 's_uu'; did you mean 'env.s_u'?"),
            (["--set", "env.s_u=big"], "'env.s_u' expects float"),
            (["--set", "s_u=1"], "'s_u' is an env field: set it as env.s_u"),
            (["--set", "episode_steps=3"], "episode_steps is derived from the env"),
        ],
    )
    def test_bad_fields_give_one_clear_line(self, tmp_path, capsys, extra, match):
        code = main(
            ["train", "--algo", "ars", "--task", "imbalance", "--out", str(tmp_path), *extra]
        )
        assert code == 2
        err = capsys.readouterr().err
        assert err.startswith("derbench train: error:") and match in err
        assert not (tmp_path / "checkpoint.pt").exists()

    def test_unknown_algorithm_is_rejected_by_the_parser(self, tmp_path, capsys):
        with pytest.raises(SystemExit) as exc:
            main(["train", "--algo", "dqn", "--task", "imbalance", "--out", str(tmp_path)])
        assert exc.value.code == 2
        assert "invalid choice: 'dqn'" in capsys.readouterr().err

    def test_missing_options_and_resume_changes(self, tmp_path, capsys):
        assert main(["train", "--algo", "ppo", "--out", str(tmp_path)]) == 2
        assert "--task is required" in capsys.readouterr().err
        assert main(["train", "--task", "imbalance", "--out", str(tmp_path)]) == 2
        assert "--algo is required" in capsys.readouterr().err
        out = tmp_path / "r"
        assert (
            main(
                [
                    "train",
                    "--algo",
                    "ars",
                    "--task",
                    "oscillation",
                    "--epochs",
                    "1",
                    "--out",
                    str(out),
                    *SMALL,
                ]
            )
            == 0
        )
        assert main(["train", "--resume", str(out), "--set", "noise=0.5"]) == 2
        assert "only --epochs may be given" in capsys.readouterr().err
        assert main(["train", "--resume", str(out), "--algo", "ppo"]) == 2
        assert "does not match" in capsys.readouterr().err
        assert main(["train", "--resume", str(tmp_path / "none")]) == 2

    def test_config_file_option(self, tmp_path):
        out = tmp_path / "c"
        args = [
            "train",
            "--algo",
            "ppo",
            "--task",
            "oscillation",
            "--config",
            str(CONFIG_DIR / "oscillation.toml"),
            "--epochs",
            "1",
            "--out",
            str(out),
            "--set",
            "minibatch_size=8",
            "--set",
            "update_epochs=1",
            *SMALL,
        ]
        assert main(args) == 0
        cfg = load_toml(out / "config.toml")
        assert cfg.lr == 1e-3 and cfg.gamma == 0.5 and cfg.minibatch_size == 8

    def test_a_runs_config_toml_trains_again_without_algo(self, tmp_path, capsys):
        """A flat file names its algorithm (a run's config.toml, even one from before the
        [env] table): --algo may be left out, and one that disagrees is refused."""
        old = tmp_path / "old.toml"
        old.write_text('algo = "ars"\ntask = "imbalance"\ndirections = 2\nepisode_steps = 3\n'
                       'attack_share = 0.3\n\n[env]\nepisode_s = 90\n')
        out = tmp_path / "run"
        assert main(["train", "--config", str(old), "--epochs", "1", "--out", str(out), *SMALL]) == 0
        cfg = load_toml(out / "config.toml")
        assert cfg.algo == "ars" and cfg.directions == 2 and cfg.env["attack_share"] == 0.3
        assert main(["train", "--algo", "ppo", "--config", str(old), "--out", str(tmp_path / "x")]) == 2
        assert "does not match" in capsys.readouterr().err

    def test_env_fields_from_set_and_from_a_config_files_env_table(self, tmp_path):
        """``--set env.<field>=value`` adds to the ``[env]`` table of ``--config FILE``; the run's
        config.toml writes them back as an ``[env]`` table and derives the horizon from them."""
        flat = tmp_path / "mine.toml"
        flat.write_text('algo = "ars"\ntask = "imbalance"\ndirections = 2\n\n[env]\ns_u = 0.5\n')
        out = tmp_path / "run"
        args = ["train", "--algo", "ars", "--config", str(flat), "--epochs", "1", "--out", str(out),
                *SMALL, "--set", "env.attack_share=0.3"]
        assert main(args) == 0
        text = (out / "config.toml").read_text()
        assert "[env]\nattack_share = 0.3\nepisode_s = 90\ns_u = 0.5\n" in text
        cfg = load_toml(out / "config.toml")
        assert cfg.env == {"attack_share": 0.3, "episode_s": 90, "s_u": 0.5} and cfg.episode_steps == 3

