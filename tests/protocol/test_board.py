"""The protocol leaderboard: reference rows, the tables and figures, the page in Chromium."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

import derbench.protocol as protocol
from derbench.errors import DerbenchError
from derbench.protocol.agents import as_agent
from derbench.protocol.boardview import load_board, markdown, render
from derbench.protocol.references import PerEpisodeConstant, pattern_search
from derbench.protocol.runner import run_split, run_splits
from derbench.protocol.splits import load_split

SHORT = {"episode_s": 120, "attack_start_s": 30, "warmup_s": 10}  # tests only: 2-minute episodes
TASK = "ieee37-imbalance-v1"
CHROMIUM = os.environ.get("DERBENCH_CHROMIUM", "/usr/bin/chromium")


def constant(c):
    return lambda obs: np.tile(c, (obs.shape[0], 1))


def test_a_per_episode_constant_gives_each_entry_its_own_offset():
    split = load_split(TASK).head(2)
    ids = [e.id for e in split.entries]
    offsets = {ids[0]: [0.05, -0.05, 0.05], ids[1]: [-0.03, 0.0, 0.03]}
    agents = [PerEpisodeConstant(offsets, "ref"), *(as_agent(constant(offsets[i]), task="imbalance") for i in ids)]
    mixed, first, second = run_splits(agents, split, backend="torch", overrides=SHORT)
    # entry k under its own offset = entry k when every row holds that offset
    assert mixed["episodes"][0] == first["episodes"][0] and mixed["episodes"][1] == second["episodes"][1]
    assert mixed["episodes"][0]["quantity"] != mixed["episodes"][1]["quantity"]
    with pytest.raises(DerbenchError, match="no offset for episode"):
        run_split(PerEpisodeConstant({ids[0]: [0, 0, 0]}, "ref"), split, backend="torch", overrides=SHORT)


def test_agents_scored_in_one_batch_get_the_results_they_get_alone():
    """On the reference engine: several agents' rows in one env, in blocks of 2 agents."""
    split = load_split(TASK).head(1)
    agents = [as_agent(constant([0.05, -0.05, 0.05]), task="imbalance"), None,
              PerEpisodeConstant({split.entries[0].id: [-0.02, 0.02, 0.0]}, "ref")]
    together = run_splits(agents, split, backend="opendss", overrides=SHORT, rows=2)
    for agent, got in zip(agents, together, strict=True):
        assert got["episodes"] == run_split(agent, split, backend="opendss", overrides=SHORT)["episodes"]


def test_the_hindsight_search_is_never_worse_than_no_defence_on_its_engine():
    split = load_split(TASK).head(1)
    found = pattern_search(split, per_episode=True, steps=(0.05,), backend="torch", overrides=SHORT)
    assert found["evaluated"] == 27
    (e,), (none,) = split.entries, run_split(None, split, backend="torch", overrides=SHORT)["episodes"]
    assert max(abs(x) for x in found["offsets"][e.id]) <= 0.1
    assert found["quantity"][e.id] < none["quantity"]  # zero is a candidate, and it is beaten here


def test_a_search_started_again_simulates_only_the_rest_and_ends_where_it_would_have(tmp_path):
    split, path = load_split(TASK).head(1), tmp_path / "search.progress.json"
    kw = {"per_episode": True, "steps": (0.05, 0.025), "backend": "torch", "overrides": SHORT, "progress": path}
    whole = pattern_search(split, **kw)
    saved = json.loads(path.read_text())
    total = len(saved["seen"][0])
    saved["seen"][0] = saved["seen"][0][:30]  # killed during the second step (27 in the first)
    path.write_text(json.dumps(saved))
    lines = []
    again = pattern_search(split, **kw, log=lines.append)
    assert again == whole
    assert "30 episodes reused" in lines[0]
    steps = [line for line in lines if line.startswith("search step")]
    assert [int(line.split("(")[1].split()[0]) for line in steps] == [0, total - 30]
    assert f"{total} simulated in all" in lines[-2]  # each batch says so when it is saved
    lines.clear()  # another search's progress (here: other steps) is not reused
    pattern_search(split, **{**kw, "steps": (0.05,)}, log=lines.append)
    assert "not reused" in lines[0] and "(27 simulated)" in lines[-1]


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    folder = tmp_path_factory.mktemp("board")
    cards = folder / "cards"
    cards.mkdir()
    rows = {"none": "none", "constant-tuned": constant([0.05, -0.05, 0.05]),
            "alpha": [constant([0.05, -0.05, 0.05]), constant([0.03, -0.03, 0.03])],
            "beta": [constant([-0.05, 0.05, 0.0]), constant([-0.02, 0.02, 0.0])]}
    for row, policy in rows.items():
        protocol.score(TASK, policy, episodes=3, backend="torch", overrides=SHORT, reps=200,
                       out=cards / f"{row}_{TASK}.json")
    return folder


def test_a_card_that_is_no_protocol_score_is_refused_by_the_board(board):
    with pytest.raises(DerbenchError, match="not a protocol score"):
        load_board(board)


def test_the_board_tabulates_every_card_with_its_interval_and_kpis(board):
    b = load_board(board, protocol_only=False)
    assert b.rows == ["none", "constant-tuned", "alpha", "beta"]  # fixed rows first
    md = markdown(b)
    first = md.split("\n\n")[0].splitlines()
    assert first[0] == f"| row | {TASK} | all tasks |"
    card = json.loads((board / "cards" / f"alpha_{TASK}.json").read_text())
    lo, hi = card["score"]["ci"]
    assert f"{card['score']['iqm']:.3f} [{lo:.3f}, {hi:.3f}] (2 runs)" in first[4]
    assert "no defence | 0 (the scale's zero)" in first[2]
    assert "| alpha | beta |" in md and "| beta | alpha |" in md  # both directions of P(X > Y)
    pairs = next(b for b in md.split("\n\n") if b.startswith("| P(X > Y)")).strip().splitlines()[2:]
    assert f"| alpha | {TASK} | `derbench score --task {TASK} --policy" in md  # each row's command
    p = {(ln.split("|")[1].strip(), ln.split("|")[2].strip()): float(ln.split("|")[3]) for ln in pairs}
    assert p[("alpha", "beta")] + p[("beta", "alpha")] == pytest.approx(1.0)


def test_the_board_command_refuses_cards_of_short_episodes_in_one_line(board, capsys):
    from derbench.cli import main

    assert main(["board", "--out", str(board), "--render-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a protocol score" in err[0]


@pytest.fixture(scope="module")
def rendered(board):
    return render(board, protocol_only=False)


def test_render_writes_the_page_the_figures_and_the_csv(rendered):
    paths = rendered
    for name in ("intervals.png", "profiles.png"):
        assert paths[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = paths["leaderboard.html"].read_text()
    assert page.count("data:image/png;base64,") == 2  # self-contained: the figures inline
    assert f"href='cards/alpha_{TASK}.json'" in page and "<code>derbench score --task" in page
    rows = paths["leaderboard.csv"].read_text().splitlines()
    assert rows[0].startswith("row,task,runs,iqm,ci_low,ci_high") and len(rows) == 5
    board_json = json.loads(paths["board.json"].read_text())
    assert [r["row"] for r in board_json["rows"]] == ["none", "constant-tuned", "alpha", "beta"]


@pytest.mark.browser
def test_the_page_opens_in_headless_chromium(rendered, tmp_path):
    if not shutil.which(CHROMIUM) and not os.path.exists(CHROMIUM):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    page = rendered["leaderboard.html"]
    shot = tmp_path / "board.png"
    dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom",
                          page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "<table id=\"scores\">" in dom.stdout and dom.stdout.count("<img") == 2
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                    "--window-size=1200,900", page.as_uri()], capture_output=True, timeout=120, check=True)
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000


def test_training_cost_is_the_median_env_steps_to_95_percent_over_the_runs_that_improved(tmp_path):
    from derbench.protocol.boardview import training_cost

    agents = []
    for k, curve in enumerate([(-300, -200, -120, -100), (-300, -120, -101, -100), (-100, -150, -200, -300)]):
        run = tmp_path / f"r{k}"
        run.mkdir()
        (run / "config.toml").write_text('backend = "compiled"\n')
        lines = ["epoch,eval/reward,time/epoch_s,time/env_steps"]
        lines += [f"{e + 1},{r},2.0,{100 * (e + 1)}" for e, r in enumerate(curve)]
        (run / "metrics.csv").write_text("\n".join(lines) + "\n")
        agents.append({"spec": str(run), "format": "derbench.policy"})
    # 95 % of the improvement (-110): run 0 at epoch 4, run 1 at epoch 3; run 2 got worse
    assert training_cost({"agents": agents}) == (350.0, 7.0, "compiled", 2, 3)
    assert training_cost({"agents": [{"spec": "x.zip", "format": "sb3"}]}) is None


@pytest.mark.parametrize("args, match", [(["--algo", "nope"], "unknown algorithm 'nope'"),
                                         (["--task", "ieee99-imbalance-v1"], "unknown task"),
                                         (["--seeds", "0"], "--seeds must be >= 1")])
def test_board_bad_input_is_one_line_before_any_work(tmp_path, capsys, args, match):
    from derbench.cli import main

    assert main(["board", "--out", str(tmp_path / "b"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]
    assert not (tmp_path / "b").exists()


def test_the_published_board_is_its_cards():
    """docs/board holds sealed protocol cards; its score table is what they give."""
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "docs" / "board"
    published = (folder / "leaderboard.md").read_text().split("\n\n")[0]
    assert markdown(load_board(folder)).split("\n\n")[0] == published
    assert "| ppo | " in published and "| sac | " in published and "(10 runs)" in published


def test_the_published_ieee8500_board_is_its_cards():
    """docs/board-ieee8500 (the tiny budget, 3 runs): its score table is its cards', every row on both tasks."""
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "docs" / "board-ieee8500"
    published = (folder / "leaderboard.md").read_text().split("\n\n")[0]
    assert markdown(load_board(folder)).split("\n\n")[0] == published
    header, _, *lines = published.splitlines()
    assert "ieee8500-oscillation-v1" in header and "ieee8500-imbalance-v1" in header
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines}
    assert all("—" not in line for line in lines), "a row misses a task"
    assert all("(3 runs)" in rows[algo] for algo in ("adam-ars", "ars", "ppo", "sac"))


def test_a_batched_scoring_env_holds_no_more_rows_than_half_the_memory(monkeypatch):
    from derbench import limits
    from derbench.protocol import runner

    monkeypatch.setattr(limits, "available_bytes", lambda: 10 * 2**30)
    assert runner.rows_that_fit("ieee8500", "opendss", runner.ROWS_PER_ENV) == 10  # 500 MiB a row
    assert runner.rows_that_fit("ieee37", "opendss", runner.ROWS_PER_ENV) == runner.ROWS_PER_ENV
    monkeypatch.setattr(limits, "available_bytes", lambda: 2**20)
    assert runner.rows_that_fit("ieee8500", "opendss", 160) == 1  # never none
    monkeypatch.setattr(limits, "available_bytes", lambda: None)  # unknown: as asked
    assert runner.rows_that_fit("ieee8500", "opendss", 160) == 160


def test_each_trained_row_names_its_budget_in_its_command():
    from derbench.protocol.boardview import reproduce

    def card(epochs):
        return {"task": {"feeder": "ieee8500"},
                "agents": [{"format": "derbench.policy", "algo": "adam-ars", "epoch": epochs}] * 3}

    base = "derbench board --out runs/board8500 --task ieee8500-oscillation-v1 --algo adam-ars --seeds 3"
    assert reproduce("adam-ars", "ieee8500-oscillation-v1", card(5)) == base + " --budget tiny"
    assert reproduce("adam-ars", "ieee8500-oscillation-v1", card(30)) == base  # small, the default
    assert reproduce("adam-ars", "ieee8500-oscillation-v1", card(100)) == base + " --budget paper"
    assert reproduce("adam-ars", "ieee8500-oscillation-v1", card(7)) == base  # no budget gives 7
    ieee37 = {"task": {"feeder": "ieee37"}, "agents": [{"spec": "none", "kind": "none"}]}
    assert reproduce("none", "ieee37-imbalance-v1", ieee37).endswith("--out runs/board/cards/none_ieee37-imbalance-v1.json")
