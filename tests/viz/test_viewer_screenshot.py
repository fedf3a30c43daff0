"""``scripts/viewer_screenshot.py``: rerun's web viewer in headless Chromium, served on loopback only.

The browser test renders a tiny recording (software WebGL: 30-60 s) and skips when playwright
or Chromium is absent; it is also ``slow``, so the default run leaves it out
(``pytest -m browser tests/viz`` runs it).
"""

import importlib.util
import io
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "viewer_screenshot.py"
CHROMIUM = os.environ.get("DERBENCH_CHROMIUM", "/usr/bin/chromium")


def _script():
    spec = importlib.util.spec_from_file_location("viewer_screenshot", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.5"])
def test_loopback_addresses_are_accepted(host):
    assert _script().loopback(host) == host


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "10.0.0.1", "localhost", "::1", ""])
def test_anything_else_is_refused(host):
    with pytest.raises(ValueError, match="127.0.0"):
        _script().loopback(host)


def test_the_browser_may_reach_only_the_server():
    local = _script()._local
    assert local("http://127.0.0.1:9090/app.wasm", "127.0.0.1")
    assert not local("https://fonts.googleapis.com/css", "127.0.0.1")
    assert not local("http://127.0.0.2:9090/", "127.0.0.1")


def test_cli_refuses_a_wide_address(tmp_path, capsys):
    rrd = tmp_path / "x.rrd"
    rrd.write_bytes(b"")
    assert _script().main([str(rrd), "--host", "0.0.0.0", "--out", str(tmp_path / "x.png")]) == 1
    assert "127.0.0" in capsys.readouterr().err and not (tmp_path / "x.png").exists()


def _rerun_children() -> list[int]:
    """Living child processes of this one that run rerun (the server must be gone)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        comm, rest = text.split("(", 1)[1].rsplit(")", 1)
        state, ppid = rest.split()[:2]
        if int(ppid) == os.getpid() and comm.startswith("rerun") and state != "Z":
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.browser
@pytest.mark.slow
def test_screenshot_of_a_tiny_recording(tmp_path):
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    from PIL import Image

    from derbench.viz.view import view_episodes

    rrd, png = tmp_path / "tiny.rrd", tmp_path / "tiny.png"
    view_episodes([("no defence", None)], feeder="ieee13", task="imbalance", attack_share=0.3, seed=0,
                  save=rrd, verbose=False, episode_s=40, attack_start_s=15)
    mod = _script()
    mod.shoot(rrd, png, chromium=CHROMIUM, width=1280, height=720, timeout=240, verbose=False)
    assert png.stat().st_size > 10_000
    data = png.read_bytes()
    assert mod.non_blank(data)
    img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(int)
    assert img.shape == (720, 1280, 3)
    # the layout really rendered: the maps' dark background and the magenta attack marks
    assert (np.abs(img - [45, 45, 50]).max(-1) < 4).mean() > 0.05
    assert (np.abs(img - [190, 30, 160]).max(-1) < 40).sum() > 200
    assert _rerun_children() == []  # the server it started is stopped
