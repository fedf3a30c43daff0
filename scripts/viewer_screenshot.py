#!/usr/bin/env python
"""Screenshot a rerun recording as rerun's web viewer shows it, in headless Chromium.

    .venv/bin/python scripts/viewer_screenshot.py episode.rrd --out docs/figures/viewer.png

1. serves the recording with rerun's own CLI (``rerun --serve-web``), bound to a loopback
   address (``--host``, 127.0.0.x only) on free ports;
2. opens the web viewer in headless Chromium through playwright (``--chromium``, default
   Debian's ``/usr/bin/chromium``; nothing is downloaded) with software WebGL (SwiftShader),
   and lets it reach nothing but that loopback address;
3. polls screenshots until one is non-blank and the picture has stopped changing for
   ``--settle`` seconds (software rendering takes 30-45 s), or ``--timeout`` is up;
4. writes the PNG, then stops the browser and the server it started.

Exit status: 0 when the picture settled, 2 when the time ran out (the last picture is
still written, with a warning), 1 when nothing could be shot.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote, urlsplit

DEFAULT_CHROMIUM = "/usr/bin/chromium"
# Software GL (no GPU on CI machines); the viewer's WebGL path works on SwiftShader.
CHROMIUM_ARGS = [
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
    "--no-sandbox", "--disable-dev-shm-usage", "--no-first-run", "--disable-extensions",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


def loopback(host: str) -> str:
    """``host`` if it is an IPv4 address in 127.0.0.0/8, else ValueError (never serve wider)."""
    try:
        ip = ipaddress.IPv4Address(host)
    except ValueError:
        raise ValueError(f"--host must be a 127.0.0.x address, got {host!r}") from None
    if ip not in ipaddress.IPv4Network("127.0.0.0/8"):
        raise ValueError(f"--host must be a loopback address (127.0.0.x), got {host}")
    return str(ip)


def free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def rerun_binary() -> str:
    """The real viewer binary: the ``rerun`` console script is a Python wrapper whose child
    would outlive a kill of the wrapper."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    exe = shutil.which("rerun")
    if exe is None:
        raise FileNotFoundError("no rerun binary (install rerun-sdk)")
    return exe


class Server:
    """``rerun --serve-web`` on ``host`` in its own process group, stopped on exit."""

    def __init__(self, rrd: Path, host: str, log):
        self.host, self.grpc_port, self.web_port = host, free_port(host), free_port(host)
        cmd = [rerun_binary(), "--serve-web", "--bind", host, "--port", str(self.grpc_port),
               "--web-viewer-port", str(self.web_port), "--hide-welcome-screen", str(rrd)]
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)

    @property
    def url(self) -> str:
        grpc = f"rerun+http://{self.host}:{self.grpc_port}/proxy"
        return f"http://{self.host}:{self.web_port}/?url={quote(grpc, safe='')}"

    def wait(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the rerun server exited with status {self.proc.returncode}")
            if listening(self.host, self.web_port) and listening(self.host, self.grpc_port):
                return
            time.sleep(0.2)
        raise TimeoutError(f"the rerun server did not listen within {timeout:.0f} s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)


def picture_stats(png: bytes) -> tuple[int, float]:
    """(number of distinct colours, share of pixels that differ from the most common one)."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    small = img.resize((img.width // 4, img.height // 4))
    colours = small.getcolors(maxcolors=1 << 20) or []
    top = max((n for n, _ in colours), default=0)
    total = small.width * small.height
    return len(colours), 1.0 - top / max(total, 1)


def non_blank(png: bytes) -> bool:
    """A rendered viewer: many colours and a good share of non-background pixels."""
    n, busy = picture_stats(png)
    return n >= 64 and busy >= 0.05


def shoot(rrd: Path, out: Path, *, host: str = "127.0.0.1", chromium: str = DEFAULT_CHROMIUM,
          width: int = 1920, height: int = 1080, timeout: float = 150.0, settle: float = 6.0,
          poll: float = 3.0, min_wait: float = 10.0, verbose: bool = True) -> bool:
    """Write ``out``; True when the picture settled, False when the time ran out (see the module
    docstring). Raises when the browser or the server cannot start or nothing could be shot."""
    host = loopback(host)
    if not Path(chromium).is_file():
        raise FileNotFoundError(f"no Chromium at {chromium} (apt-get install chromium)")
    from playwright.sync_api import sync_playwright  # after the checks: they need no browser
    say = (lambda msg: print(msg, file=sys.stderr)) if verbose else (lambda msg: None)
    t0 = time.monotonic()
    with tempfile.TemporaryFile() as log:
        server = Server(rrd, host, log)
        try:
            server.wait(30.0)
            say(f"serving {rrd} at {server.url}")
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS,
                                             timeout=60_000)
                try:
                    page = browser.new_page(viewport={"width": width, "height": height})
                    # only the loopback server: fonts, analytics etc. are refused, not waited for
                    page.route("**/*", lambda route: route.continue_() if _local(route.request.url, host)
                               else route.abort())
                    page.goto(server.url, wait_until="load", timeout=60_000)
                    page.wait_for_selector("canvas", timeout=60_000)
                    settled, last, stable_since = False, None, None
                    end = t0 + timeout
                    while time.monotonic() < end:
                        time.sleep(poll)
                        png = page.screenshot(timeout=60_000)
                        now = time.monotonic()
                        ok = non_blank(png)
                        if ok and png == last:
                            stable_since = stable_since or now
                            if now - stable_since >= settle and now - t0 >= min_wait:
                                settled = True
                                break
                        else:
                            stable_since = None
                        last = png if ok else last
                        say(f"  {now - t0:5.1f} s: {'rendered' if ok else 'blank'}")
                    if last is None:
                        raise RuntimeError(f"nothing rendered within {timeout:.0f} s")
                    out.parent.mkdir(parents=True, exist_ok=True)
                    out.write_bytes(last)
                finally:
                    browser.close()
        except BaseException:
            log.seek(0)
            tail = log.read().decode(errors="replace").strip().splitlines()[-5:]
            if tail:
                say("rerun server log (last lines):\n  " + "\n  ".join(tail))
            raise
        finally:
            server.stop()
    say(f"wrote {out} after {time.monotonic() - t0:.0f} s" + ("" if settled else " (not settled: time ran out)"))
    return settled


def _local(url: str, host: str) -> bool:
    parts = urlsplit(url)
    return parts.scheme in ("data", "blob") or parts.hostname == host


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd", type=Path, help="the recording (.rrd)")
    ap.add_argument("--out", type=Path, default=Path("viewer.png"), help="the PNG to write")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to serve on (127.0.0.x)")
    ap.add_argument("--chromium", default=DEFAULT_CHROMIUM, help="the Chromium executable")
    ap.add_argument("--size", default="1920x1080", help="viewport WIDTHxHEIGHT in CSS pixels")
    ap.add_argument("--timeout", type=float, default=150.0, help="seconds before giving up waiting")
    ap.add_argument("--settle", type=float, default=6.0, help="seconds the picture must stay unchanged")
    ap.add_argument("--palette", action="store_true",
                    help="store the PNG with a 256-colour palette (about half the bytes; for docs)")
    args = ap.parse_args(argv)
    if not args.rrd.is_file():
        ap.error(f"no recording at {args.rrd}")
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
        settled = shoot(args.rrd, args.out, host=args.host, chromium=args.chromium, width=width, height=height,
                        timeout=args.timeout, settle=args.settle)
        if args.palette:
            from PIL import Image

            Image.open(args.out).convert("RGB").quantize(256).save(args.out, optimize=True)
    except Exception as err:  # noqa: BLE001 - one line, not a traceback (playwright has its own errors)
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        return 1
    return 0 if settled else 2


if __name__ == "__main__":
    sys.exit(main())
