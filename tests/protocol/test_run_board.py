"""A whole board on the smallest task: train, score, keep, and reuse everything when run again.
Slow: one IEEE 13 run at the tiny budget and two whole test splits on OpenDSS."""

import pytest

from derbench.protocol.board import run_board
from derbench.protocol.scorecard import load_scorecard

TASK = "ieee13-imbalance-v1"


@pytest.mark.slow
def test_a_board_run_again_reuses_its_runs_its_cards_and_no_defence(tmp_path, monkeypatch):
    import derbench.protocol.api as api

    lines = []
    cards = run_board(tmp_path, tasks=[TASK], algos=["ars"], seeds=[0], budget="tiny", references=False,
                      log=lines.append)
    assert [c.name for c in cards] == [f"none_{TASK}.json", f"ars_{TASK}.json"]
    ars = load_scorecard(cards[1])
    assert ars["protocol_score"] and ars["engine"] == "opendss" and len(ars["score"]["runs"]) == 1
    assert ars["agents"][0]["epoch"] == 5  # the tiny budget's ARS epochs
    assert any(line.startswith("trained ars_ieee13-imbalance_s0") for line in lines)
    (kept,) = (tmp_path / "baselines").glob(f"none_{TASK}_*.json")
    before = {c: c.read_bytes() for c in cards}
    lines.clear()
    again = run_board(tmp_path, tasks=[TASK], algos=["ars"], seeds=[0], budget="tiny", references=False,
                      log=lines.append)
    assert again == cards and {c: c.read_bytes() for c in cards} == before
    assert not any(line.startswith(("trained", "scored")) for line in lines)
    cards[1].unlink()  # a card lost: scored again from the kept run, no defence from baselines/
    monkeypatch.setattr(api, "_BASELINES", {})  # as in a new process
    lines.clear()
    run_board(tmp_path, tasks=[TASK], algos=["ars"], seeds=[0], budget="tiny", references=False,
              log=lines.append)
    assert any(str(kept) in line for line in lines) and not any(line.startswith("trained") for line in lines)
    assert load_scorecard(cards[1])["score"]["runs"] == ars["score"]["runs"]
