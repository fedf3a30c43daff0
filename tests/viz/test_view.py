"""``derbench view``: the .rrd reads back with rerun's reader and holds the documented entities."""

import socket

import numpy as np
import pytest

from derbench.cli import main
from derbench.evaluation import evaluate
from derbench.grid.feeder import load_feeder
from derbench.viz.entities import MAP_ENTITIES, SERIES
from derbench.viz.readback import episode_roots, load_traces, read_rrd

from ._helpers import SHORT, write_policy

T = SHORT["episode_s"]
TIME_SERIES = [*SERIES, "attack/window", "worst_bus"]
STATIC = ["scenario", "summary"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_view_save_reads_back_with_one_sample_per_second(tmp_path, capsys):
    out = tmp_path / "ep.rrd"
    code = main(["view", "--feeder", "ieee37", "--task", "imbalance", "--attack", "0.3", "--policy", "none",
                 "--seed", "1", "--episode-s", "40", "--save", str(out)])
    assert code == 0
    assert out.stat().st_size > 10_000
    ents = read_rrd(out)
    assert episode_roots(ents) == ["no_defence"]
    for rel in [*SERIES, *MAP_ENTITIES]:
        ent = ents[f"/no_defence/{rel}"]
        np.testing.assert_array_equal(ent.times["sim_time"], np.arange(40))  # one row per second
    assert "wrote" in capsys.readouterr().out


def test_comparison_roots_entities_and_values(recorded):
    res, path = recorded
    ents = read_rrd(path)
    assert episode_roots(ents) == ["no_defence", "trained"]
    for root, tr in zip(("no_defence", "trained"), res.traces, strict=True):
        for rel in SERIES:
            ent = ents[f"/{root}/{rel}"]
            t, values = ent.series()
            np.testing.assert_array_equal(t, np.arange(T))
            assert values.shape[0] == T and np.isfinite(values).all()
            assert "SeriesLines:names" in ent.static  # styled once, statically
        for rel in STATIC:
            assert f"/{root}/{rel}" in ents
        np.testing.assert_allclose(ents[f"/{root}/voltage/worst_bus"].series()[1], tr.v_worst_bus)
        np.testing.assert_allclose(ents[f"/{root}/offsets"].series()[1], tr.offsets)
    # the attack window: a state change at 0 (no attack) and at the attack start
    win = ents["/no_defence/attack/window"]
    np.testing.assert_array_equal(win.times["sim_time"], [0, SHORT["attack_start_s"]])
    assert [s[0] for s in win.rows["StateChange:state"]] == ["no attack", "attack"]
    active = ents["/no_defence/attack/active"].series()[1][:, 0]
    np.testing.assert_array_equal(active, (np.arange(T) >= SHORT["attack_start_s"]).astype(float))
    text = ents["/trained/scenario"].static["TextDocument:text"][0]
    assert "imbalance" in text and "30 %" in text and "scenario seed 3" in text
    # the policy acts, no defence does not; both saw the same scenario
    none, trained = res.traces
    assert np.all(none.offsets == 0) and np.abs(trained.offsets).max() > 0.01
    assert none.scenario == trained.scenario
    np.testing.assert_allclose(none.v_worst_bus[:1], trained.v_worst_bus[:1])  # same start


def test_no_defence_row_is_the_evaluation_episode(recorded):
    res, _ = recorded
    ev = evaluate(None, feeder="ieee37", task="imbalance", attack_share=0.3, episodes=1, seed=3, **SHORT)
    got = res.traces[0].metrics
    # A batch of 2 rows against 1: the matrix products' blocking differs in the last bits
    # (~1e-13 pu), which OpenDSS's solve with IEEE 37's near-ideal controlled regulator
    # (XHL 0.01 %, an ill-conditioned Y) amplifies to ~1e-9 pu on this smooth episode; with
    # regulator='fixed' the two agree to 6e-13, and on the torch backend bit for bit.
    for key in ("vi_pre_max", "vi_attack_max", "vo_attack_max", "reward"):
        assert got[key] == pytest.approx(ev.episodes[0][key], rel=1e-7)
    # and the streamed seconds are the evaluation's trace
    tr = ev.rollout.trace[0]
    np.testing.assert_allclose(res.traces[0].vi_worst, tr["vi_worst"].numpy(), rtol=1e-7)
    np.testing.assert_allclose(res.traces[0].v_worst_bus, tr["v_worst_bus"].numpy(), rtol=1e-7)
    np.testing.assert_allclose(res.traces[0].q_att, tr["q_att"].numpy(), rtol=1e-7, atol=1e-5)  # kvar


def test_load_traces_round_trip(recorded):
    res, path = recorded
    back = load_traces(path)
    assert [b.label for b in back] == [t.label for t in res.traces]
    for a, b in zip(res.traces, back, strict=True):
        for name in ("t", "v_worst_bus", "v_range", "vi_worst", "vo_worst", "offsets", "q_def", "q_att", "p_def"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name))
        np.testing.assert_array_equal(b.attack_active, a.attack_active)
        assert b.worst_bus == a.worst_bus and b.scenario == a.scenario
        assert b.metrics["vi_attack_max"] == pytest.approx(a.metrics["vi_attack_max"])


def test_feeder_map_one_point_per_bus_one_strip_per_line(recorded):
    _, path = recorded
    feeder = load_feeder("ieee37")
    ents = read_rrd(path)
    lines = {tuple(sorted(e)) for e in feeder.edges if e[0] != e[1]}
    for root in ("no_defence", "trained"):
        buses = ents[f"/{root}/map/buses"]
        assert len(buses.static["Points2D:positions"]) == len(feeder.bus_names)
        assert buses.static["Points2D:labels"] == list(feeder.bus_names)
        strips = ents[f"/{root}/map/lines"]
        assert len(strips.static["LineStrips2D:strips"]) == len(lines)
        # animated: one colour per bus / line every second
        assert len(buses.rows["Points2D:colors"]) == T
        assert all(len(c) == len(feeder.bus_names) for c in buses.rows["Points2D:colors"])
        assert all(len(c) == len(lines) for c in strips.rows["LineStrips2D:colors"])
        att = ents[f"/{root}/map/attackers"]
        assert len(att.static["Points2D:positions"]) == feeder.n_inverters
        assert len(ents[f"/{root}/map/vi"].static["Points2D:positions"]) == len(feeder.imbalance_buses)
    # the colours change once the attack starts (voltages move)
    cols = np.asarray(ents["/no_defence/map/buses"].rows["Points2D:colors"])
    assert (cols[-1] != cols[0]).any()


def test_blueprint_is_in_the_file(recorded):
    from rerun.chunk import RrdReader

    _, path = recorded
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1


# -- bad input ------------------------------------------------------------------------
@pytest.mark.parametrize("spec, match", [("/no/such/run", "does not exist"), ("EMPTY_DIR", "holds no policy.pt")])
def test_missing_policy_is_one_clear_line(spec, match, tmp_path, capsys):
    if spec == "EMPTY_DIR":
        spec = str(tmp_path)
    assert main(["view", "--policy", spec, "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not (tmp_path / "x.rrd").exists()


def test_policy_for_another_task_or_feeder(tmp_path, capsys):
    osc = write_policy(tmp_path / "osc" / "policy.pt", task="oscillation")
    assert main(["view", "--task", "imbalance", "--policy", str(osc.parent)]) == 2
    assert "task='oscillation'" in capsys.readouterr().err
    other = write_policy(tmp_path / "f13" / "policy.pt", feeder="ieee13")
    assert main(["view", "--task", "imbalance", "--policy", str(other)]) == 2
    assert "feeder='ieee13'" in capsys.readouterr().err


def test_unwritable_output_fails_before_the_work(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["view", "--save", str(blocker / "ep.rrd")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_connect_to_nothing_falls_back_to_the_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    port = _free_port()
    code = main(["view", "--episode-s", "20", "--no-map", "--connect", f"127.0.0.1:{port}"])
    assert code == 0
    captured = capsys.readouterr()
    assert f"nothing is listening at rerun+http://127.0.0.1:{port}/proxy" in captured.err
    assert str(tmp_path / "episode.rrd") in captured.err and f"wrote {tmp_path / 'episode.rrd'}" in captured.out
    t, _ = read_rrd(tmp_path / "episode.rrd")["/no_defence/vi_worst"].series()
    np.testing.assert_array_equal(t, np.arange(20))  # the data is all there


def test_connect_with_save_falls_back_to_that_file(tmp_path, capsys):
    out = tmp_path / "mine.rrd"
    code = main(["view", "--episode-s", "10", "--no-map", "--connect", f"127.0.0.1:{_free_port()}",
                 "--save", str(out)])
    assert code == 0 and out.stat().st_size > 0
    assert str(out) in capsys.readouterr().err


def test_connect_to_a_listening_viewer_streams_there(tmp_path):
    """A gRPC server (rerun's own, in-process) receives the episode; --save keeps a copy."""
    import rerun as rr

    port = _free_port()
    server = rr.RecordingStream("derbench-test-server")
    server.serve_grpc(grpc_port=port)
    try:
        out = tmp_path / "copy.rrd"
        code = main(["view", "--episode-s", "5", "--no-map", "--connect", f"127.0.0.1:{port}", "--save", str(out)])
        assert code == 0
        assert read_rrd(out)["/no_defence/vi_worst"].series()[0].tolist() == [0, 1, 2, 3, 4]
    finally:
        server.disconnect()


def test_a_viewer_lost_while_streaming_leaves_the_data_in_the_fallback_file(tmp_path, capsys):
    """Something listens (the probe passes) but it is no rerun viewer: the stream fails."""
    import threading

    from derbench.viz.view import view_episodes

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)

    def accept_and_drop():
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            conn.close()

    threading.Thread(target=accept_and_drop, daemon=True).start()
    try:
        fallback = tmp_path / "kept.rrd"
        res = view_episodes([("no defence", None)], connect=f"127.0.0.1:{srv.getsockname()[1]}",
                            fallback=fallback, with_map=False, episode_s=12)
    finally:
        srv.close()
    assert res.file == fallback and res.notes and "did not receive everything" in res.notes[-1]
    assert str(fallback) in capsys.readouterr().err
    assert read_rrd(fallback)["/no_defence/vi_worst"].series()[0].tolist() == list(range(12))
    assert not list(tmp_path.glob(".*partial"))  # the spool became the file


def test_a_reachable_viewer_leaves_no_spool_behind(tmp_path):
    import rerun as rr

    from derbench.viz.view import view_episodes

    port = _free_port()
    server = rr.RecordingStream("derbench-test-server")
    server.serve_grpc(grpc_port=port)
    try:
        res = view_episodes([("no defence", None)], connect=f"127.0.0.1:{port}", fallback=tmp_path / "f.rrd",
                            with_map=False, episode_s=3)
    finally:
        server.disconnect()
    assert res.file is None and res.live and not res.notes
    assert not list(tmp_path.iterdir())
