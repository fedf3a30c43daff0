"""``derbench.protocol.score`` end to end, the scorecard's schema and seal, ``derbench score``."""

import json

import numpy as np
import pytest

import derbench.protocol as protocol
from derbench.cli import main
from derbench.errors import DerbenchError
from derbench.protocol.scorecard import SCHEMA, SCHEMA_VERSION, load_scorecard, seal

SHORT = {"episode_s": 120, "attack_start_s": 30, "warmup_s": 10}


def halve(obs):
    """A fixed policy on arrays: -0.05 pu on phase a, +0.05 on b (a crude imbalance answer)."""
    return np.tile([-0.05, 0.05, 0.0], (obs.shape[0], 1))


@pytest.fixture(scope="module")
def card(tmp_path_factory):
    out = tmp_path_factory.mktemp("card") / "card.json"
    # two runs of one agent (as for two seeds), 3 episodes, the torch engine, short episodes
    c = protocol.score("ieee37-imbalance-v1", [halve, "none"], episodes=3, backend="torch",
                       overrides=SHORT, out=out, reps=200)
    return c, out


def test_the_card_holds_the_score_block_and_what_was_run(card):
    c, out = card
    assert c["schema_version"] == SCHEMA_VERSION and c["task"]["id"] == "ieee37-imbalance-v1"
    s = c["score"]
    assert len(s["runs"]) == 2 and s["runs"][1] == 0.0  # no defence scores 0 against itself
    assert s["iqm"] == pytest.approx(float(np.mean(s["runs"])))  # two runs: the trimmed mean is the mean
    assert len(s["ci"]) == 2 and s["ci"][0] <= s["iqm"] <= s["ci"][1]
    assert [e["id"] for e in s["per_episode"]] == ["test-000", "test-001", "test-002"]
    assert all(len(e["policy"]) == 2 for e in s["per_episode"])
    assert c["split"] == {**c["split"], "name": "test", "episodes": 3, "complete": False}
    assert c["split"]["sha256"] == protocol.load_split("ieee37-imbalance-v1").sha256
    assert c["protocol_score"] is False and c["env_overrides"] == SHORT and c["engine"] == "torch"
    assert "ieee37.toml" in c["feeder_files"] and all(len(h) == 64 for h in c["feeder_files"].values())
    assert {"cpu", "torch", "threads"} <= set(c["hardware"])
    assert c["kpis"]["runs"][1]["safety_node_s"] == c["kpis"]["none"]["safety_node_s"]
    assert c["agents"][1]["spec"] == "none"
    assert set(SCHEMA["required"]) <= set(c)
    assert load_scorecard(out) == json.loads(out.read_text())


def test_an_edited_card_and_another_schema_version_are_refused(card, tmp_path):
    c, out = card
    edited = json.loads(out.read_text())
    edited["score"]["iqm"] = 0.99
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(DerbenchError, match="was edited after it was written") as err:
        load_scorecard(tmp_path / "edited.json")
    assert "\n" not in str(err.value)
    other = seal({**json.loads(out.read_text()), "schema_version": 99})
    (tmp_path / "v99.json").write_text(json.dumps(other))
    with pytest.raises(DerbenchError, match=r"schema version 99; this derbench reads version 1"):
        load_scorecard(tmp_path / "v99.json")


def test_cli_scores_and_checks(tmp_path, capsys):
    out = tmp_path / "c.json"
    # no defence as the agent: one run of one 700 s episode (the agents' kinds are tested elsewhere)
    rc = main(["score", "--task", "ieee13-oscillation-v1", "--policy", "none",
               "--episodes", "1", "--backend", "torch", "--out", str(out), "--reps", "50"])
    text = capsys.readouterr().out
    assert rc == 0 and "score 0.000" in text and "not a protocol score" in text
    assert main(["score", "--check", str(out)]) == 0
    assert "sha256 ok" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--task", "ieee37-imbalanse-v1"], "unknown task 'ieee37-imbalanse-v1'; did you mean 'ieee37-imbalance-v1'?"),
    (["--task", "ieee37-imbalance-v1", "--split", "train"], "unknown split 'train'; known splits: validation, test"),
    (["--task", "ieee37-imbalance-v1", "--policy", "derbench.nothing:f"], "cannot import derbench.nothing"),
])
def test_cli_bad_input_is_one_line(tmp_path, capsys, argv, message):
    argv = ["score", "--out", str(tmp_path / "x.json"), *argv]
    if "--policy" not in argv:
        argv += ["--policy", "none"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_cli_wrong_action_shape_is_one_line(tmp_path, capsys):
    mod = tmp_path / "bad_agent.py"
    mod.write_text("import numpy as np\ndef act(obs):\n    return np.zeros((obs.shape[0], 9))\n")
    rc = main(["score", "--task", "ieee13-imbalance-v1", "--policy", f"{mod}:act", "--episodes", "1",
               "--backend", "torch", "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "expected [2, 3]" in err


def test_no_defence_kept_in_a_folder_is_reused_by_the_next_process_and_gives_the_same_card(
        card, tmp_path, monkeypatch):
    import derbench.protocol.api as api

    kw = {"episodes": 3, "backend": "torch", "overrides": SHORT, "reps": 200, "baselines": tmp_path}
    monkeypatch.setattr(api, "_BASELINES", {})
    first = protocol.score("ieee37-imbalance-v1", [halve, "none"], **kw)
    (kept,) = tmp_path.glob("none_ieee37-imbalance-v1_*.json")
    monkeypatch.setattr(api, "_BASELINES", {})  # as in a new process: only the file is left
    lines = []
    again = protocol.score("ieee37-imbalance-v1", [halve, "none"], **kw, log=lines.append)
    assert any(str(kept) in line for line in lines)
    for c in (first, again, card[0]):
        assert c["score"]["runs"] == card[0]["score"]["runs"] and c["kpis"] == card[0]["kpis"]
    monkeypatch.setattr(api, "_BASELINES", {})  # another split's (here: fewer episodes) is its own
    protocol.score("ieee37-imbalance-v1", "none", **{**kw, "episodes": 2})
    assert len(list(tmp_path.glob("none_*.json"))) == 2
