"""The dashboard as a person sees it: a recording in the real rerun web viewer, in headless Chromium.

Used by the browser tests (tests/telemetry/test_web_viewer.py) and to regenerate the docs'
screenshot (docs/telemetry.md)::

    .venv/bin/python -m afrg_telemetry.webview out/up/run.rrd docs/img/telemetry-dashboard.png

Why it is built this way:

- The viewer ingests incoming messages for at most 10 ms per frame (rerun's ``App::receive_messages``)
  and, headless, draws every frame on the software rasteriser (SwiftShader: the viewer shows a
  "Software rasterizer" badge), at about a frame a second on a loaded 2-core machine. A recording
  as the bridge writes it holds thousands of small chunks (4,000 for a 20 s run), so the viewer
  would take many minutes to reach its end. :func:`optimized` compacts it first with ``rerun rrd
  optimize`` (the same data in ~140 chunks: seconds).
- The page is driven over the DevTools protocol, because Chromium's ``--screenshot`` fires before
  the viewer's wasm has started; :func:`watch` polls screenshots until a condition on the pixels
  holds or a deadline passes.
- Every process is started on free loopback ports (``--bind 127.0.0.1``) and stopped by its PID.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from PIL import Image

from afrg_shared.procs import ManagedProcess, free_port, wait_for

from .service import rerun_binary

CHROMIUM = "/usr/bin/chromium"
#: The page may load only from loopback: the viewer's font preconnects must not leave the machine.
LOOPBACK_ONLY = "MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"
#: The size the dashboard's blueprint is laid out for (the docs' screenshot has it too).
WINDOW_SIZE = (1400, 900)
#: Rows of the viewer's top bar (its "latency" label changes on every frame while data arrives).
TOP_BAR_PX = 40


def optimized(recording: Path, out: Path, timeout_s: float = 300.0) -> Path:
    """``rerun rrd optimize``: ``recording`` with its chunks compacted, written to ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    done = subprocess.run([rerun_binary(), "rrd", "optimize", str(recording), "-o", str(out)],
                          capture_output=True, text=True, timeout=timeout_s)
    if done.returncode != 0 or not out.exists():
        raise RuntimeError(f"rerun rrd optimize {recording} failed:\n{done.stderr[-2000:]}")
    return out


@dataclass(frozen=True)
class WebViewer:
    """A running ``rerun --serve-web``: its gRPC proxy port and the port of its web page."""

    grpc_port: int
    http_port: int

    @property
    def page_url(self) -> str:
        """The viewer page, opening the server's recordings."""
        proxy = urllib.parse.quote(f"rerun+http://127.0.0.1:{self.grpc_port}/proxy", safe="")
        return f"http://127.0.0.1:{self.http_port}/?url={proxy}"


def _http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as reply:
            return reply.status == 200
    except OSError:
        return False


@contextlib.contextmanager
def serve_web(*recordings: Path, log_dir: Path, timeout_s: float = 120.0) -> Iterator[WebViewer]:
    """``rerun --serve-web --bind 127.0.0.1 [RECORDING...]`` on free ports, stopped by PID on exit."""
    rerun = rerun_binary()
    subprocess.run([rerun, "analytics", "disable"], capture_output=True, timeout=60)
    viewer = WebViewer(free_port(), free_port())
    proc = ManagedProcess("rerun-web", [rerun, "--serve-web", "--bind", "127.0.0.1", "--port", str(viewer.grpc_port),
                                        "--web-viewer-port", str(viewer.http_port), *map(str, recordings)],
                          log_dir=log_dir)
    try:
        if not wait_for(lambda: _http_ok(f"http://127.0.0.1:{viewer.http_port}/") or not proc.alive(), timeout_s, 0.2) \
                or not proc.alive():
            raise RuntimeError(f"rerun --serve-web did not come up:\n{proc.output()[-2000:]}")
        yield viewer
    finally:
        proc.stop(timeout_s=10.0)


class DevTools:
    """The few DevTools-protocol calls needed, over the page target's websocket.

    Parameters
    ----------
    websocket
        A connected ``websockets.sync`` client of the page target.
    reply_timeout_s
        How long one call may wait for its reply (a screenshot waits for a frame: seconds on a
        loaded machine).
    """

    def __init__(self, websocket, reply_timeout_s: float = 300.0) -> None:
        self._ws = websocket
        self._id = 0
        self.reply_timeout_s = reply_timeout_s

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            message = json.loads(self._ws.recv(timeout=self.reply_timeout_s))
            if message.get("id") == self._id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]

    def screenshot(self) -> Image.Image:
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return Image.open(io.BytesIO(data)).convert("RGB")


@contextlib.contextmanager
def headless_chromium(chromium: str, profile: Path, log_dir: Path,
                      window_size: tuple[int, int] = WINDOW_SIZE, start_timeout_s: float = 180.0) -> Iterator[DevTools]:
    """Headless Chromium (software rendering, loopback only) on ``about:blank``, stopped by PID on exit."""
    from websockets.sync.client import connect  # ships with mujoco (robot_sim's dependency)

    browser = ManagedProcess("chromium", [
        chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--host-resolver-rules={LOOPBACK_ONLY}", f"--user-data-dir={profile}",
        f"--window-size={window_size[0]},{window_size[1]}",
        "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", "about:blank",
    ], log_dir=log_dir)
    try:
        port_file = profile / "DevToolsActivePort"
        if not wait_for(lambda: (port_file.exists() and bool(port_file.read_text().strip())) or not browser.alive(),
                        start_timeout_s, 0.1) or not browser.alive():
            raise RuntimeError(f"chromium did not start:\n{browser.output()[-2000:]}")
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=60) as reply:
            page = next(t for t in json.load(reply) if t["type"] == "page")["webSocketDebuggerUrl"]
        with connect(page, max_size=None, open_timeout=60) as websocket:
            devtools = DevTools(websocket)
            devtools.call("Page.enable")
            yield devtools
    finally:
        browser.stop(timeout_s=10.0)


def watch(devtools: DevTools, viewer: WebViewer, ready: Callable[[Image.Image], bool],
          deadline_s: float, poll_s: float = 1.0, *, navigate: bool = True) -> tuple[Image.Image, bool, float]:
    """Open the viewer page (unless ``navigate`` is false: it is open) and screenshot it until
    ``ready(screenshot)`` or ``deadline_s`` passes.

    Returns
    -------
    tuple
        The last screenshot, whether it was ready, and the seconds it took.
    """
    start = time.monotonic()
    if navigate:
        devtools.call("Page.navigate", url=viewer.page_url)
    shot, is_ready = None, False
    while not is_ready and time.monotonic() - start < deadline_s:
        time.sleep(poll_s)  # the polling interval: a screenshot costs the viewer a frame
        try:
            shot = devtools.screenshot()
        except RuntimeError:  # "Not attached to an active page": still navigating
            continue
        is_ready = ready(shot)
    if shot is None:
        raise RuntimeError(f"no screenshot of {viewer.page_url} within {deadline_s:.0f} s")
    return shot, is_ready, time.monotonic() - start


class Settled:
    """A ``ready`` condition for :func:`watch`: the dashboard is drawn and has stopped changing.

    True once ``repeats`` screenshots in a row are identical below the viewer's top bar and the
    view is not the viewer's empty start page (it has many colours).
    """

    def __init__(self, repeats: int = 3, min_colours: int = 500) -> None:
        self.repeats = repeats
        self.min_colours = min_colours
        self._last: np.ndarray | None = None
        self._same = 0

    def __call__(self, shot: Image.Image) -> bool:
        pixels = np.asarray(shot)[TOP_BAR_PX:]
        same = self._last is not None and self._last.shape == pixels.shape and np.array_equal(self._last, pixels)
        self._same = self._same + 1 if same else 0
        self._last = pixels
        colours = len(shot.getcolors(1 << 20) or [])
        return self._same >= self.repeats - 1 and colours >= self.min_colours


def save_small_png(shot: Image.Image, path: Path) -> Path:
    """``shot`` as a palette PNG (256 colours: a dashboard has few), a few hundred kB at most."""
    path.parent.mkdir(parents=True, exist_ok=True)
    shot.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
    return path


def screenshot_recording(recording: Path, png: Path, *, chromium: str = CHROMIUM, work_dir: Path | None = None,
                         deadline_s: float = 900.0) -> bool:
    """The dashboard of ``recording`` once it has settled, saved to ``png``; False if it never settled."""
    import tempfile

    with contextlib.ExitStack() as stack:
        work = Path(work_dir or stack.enter_context(tempfile.TemporaryDirectory(prefix="afrg-webview-")))
        compact = optimized(recording, work / "optimized.rrd")
        viewer = stack.enter_context(serve_web(compact, log_dir=work / "logs"))
        devtools = stack.enter_context(headless_chromium(chromium, work / "chromium-profile", work / "logs"))
        shot, settled, _ = watch(devtools, viewer, Settled(), deadline_s, poll_s=5.0)
        save_small_png(shot, png)
        return settled


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m afrg_telemetry.webview",
                                     description="Screenshot a recording's dashboard in the rerun web viewer "
                                                 "(headless Chromium).")
    parser.add_argument("recording", type=Path, help="an .rrd, e.g. out/up/run.rrd")
    parser.add_argument("png", type=Path, help="where to write the screenshot")
    parser.add_argument("--chromium", default=CHROMIUM)
    parser.add_argument("--deadline-s", type=float, default=900.0, help="give up waiting for the view to settle")
    args = parser.parse_args(argv)
    if not Path(args.chromium).exists():
        print(f"no {args.chromium}: apt-get install --no-install-recommends chromium", file=sys.stderr)
        return 2
    settled = screenshot_recording(args.recording, args.png, chromium=args.chromium, deadline_s=args.deadline_s)
    size_kb = args.png.stat().st_size / 1e3
    print(f"wrote {args.png} ({size_kb:.0f} kB){'' if settled else ' (the view had not settled by the deadline)'}")
    return 0 if settled else 1


if __name__ == "__main__":
    sys.exit(main())
