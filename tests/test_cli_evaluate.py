"""``derbench evaluate`` end to end (in-process, real OpenDSS)."""

import json

import pytest

from derbench.cli import main


def test_evaluate_writes_per_episode_and_summary_metrics(tmp_path, capsys):
    out = tmp_path / "results.json"
    code = main(["evaluate", "--feeder", "ieee37", "--task", "imbalance", "--attack", "0.3",
                 "--policy", "none", "--episodes", "2", "--seed", "0", "--out", str(out)])
    assert code == 0
    data = json.loads(out.read_text())
    assert len(data["episodes"]) == 2
    for key in ("vo_pre_max", "vo_attack_max", "vi_pre_mean", "vi_attack_max", "reward", "converged", "wall_s"):
        assert key in data["episodes"][0]
    assert data["summary"]["vi_attack_max"] > data["summary"]["vi_pre_max"]
    assert data["config"]["attack_share"] == 0.3 and data["config"]["policy"] == "none"
    assert data["config"]["regulator"] == "control"  # IEEE 37's default
    assert "VI att max" in capsys.readouterr().out


def test_evaluate_runs_the_fixed_tap_variant_on_request(tmp_path):
    paths = {reg: tmp_path / f"{reg}.json" for reg in ("control", "fixed")}
    for reg, path in paths.items():
        assert main(["evaluate", "--task", "imbalance", "--attack", "0.3", "--episodes", "1",
                     "--regulator", reg, "--out", str(path)]) == 0
    data = {reg: json.loads(path.read_text()) for reg, path in paths.items()}
    assert data["fixed"]["config"]["regulator"] == "fixed"
    # the wye regulator holds one phase to ground: the feeder is unbalanced before the attack
    assert data["control"]["summary"]["vi_pre_max"] > 1.3 * data["fixed"]["summary"]["vi_pre_max"]  # 1.28 vs 0.88 %


@pytest.mark.parametrize(
    "args, match",
    [
        (["--attack", "0.9"], "must be in"),
        (["--policy", "/no/such/run"], "does not exist"),
    ],
)
def test_evaluate_bad_input_is_one_clear_line(args, match, capsys):
    assert main(["evaluate", "--episodes", "1", *args]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err


def test_an_unknown_feeder_is_refused_by_the_parser_in_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--episodes", "1", "--feeder", "ieee99"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "unknown feeder 'ieee99'; available:" in err and err.count("\n") == 1


def test_unwritable_output_fails_before_the_work(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a file where a folder would have to be: unwritable even for root
    assert main(["evaluate", "--episodes", "1", "--out", str(blocker / "r.json")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_evaluate_deploys_a_central_policy_on_every_inverter(tmp_path):
    from tests.viz._helpers import write_policy

    policy = write_policy(tmp_path / "policy.pt", task="imbalance", feeder="ieee13")
    data = {}
    for mode in ("central", "local"):
        out = tmp_path / f"{mode}.json"
        assert main(["evaluate", "--feeder", "ieee13", "--task", "imbalance", "--policy", str(policy),
                     "--episodes", "1", "--backend", "torch", "--deploy", mode, "--out", str(out)]) == 0
        data[mode] = json.loads(out.read_text())
    assert data["local"]["config"]["deploy"] == "local" and data["central"]["config"]["deploy"] == "central"
    # the inverters see different nodes, so the deployed policy acts differently
    assert data["local"]["summary"]["reward"] != data["central"]["summary"]["reward"]
