"""Developer tool: a PNG of a recording in Rerun's web viewer, rendered by headless Chromium (docs/img/rerun.png).

`python -m rerun_bridge.screenshot RECORDING.rrd OUT.png` starts `rerun RECORDING --web-viewer` on free
ports, opens the viewer in headless Chromium (software WebGL), waits until the viewer has drawn, and
captures the page through the DevTools protocol over a pipe (no third-party client needed). Every
process it starts is stopped before it returns.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

log = logging.getLogger("rerun_bridge.screenshot")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _DevTools:
    """DevTools protocol over `--remote-debugging-pipe` (fd 3: commands in, fd 4: events out, NUL-separated JSON)."""

    def __init__(self, chromium: str, args: list[str], log_file: Any = subprocess.DEVNULL) -> None:
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def _map_fds() -> None:
            # Move both ends out of the way first: either may already sit on fd 3 or 4.
            r, w = os.dup(to_child_r), os.dup(from_child_w)
            os.dup2(r, 3)
            os.dup2(w, 4)

        self.proc = subprocess.Popen(
            [chromium, "--remote-debugging-pipe", *args],
            # close_fds would run after preexec_fn and close 3 and 4 again; Python's own fds are non-inheritable.
            close_fds=False,
            preexec_fn=_map_fds,
            stdout=subprocess.DEVNULL,
            stderr=log_file,
            start_new_session=True,
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._buffer = b""
        self._next_id = 0

    def call(self, method: str, session_id: str | None = None, **params: Any) -> dict[str, Any]:
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params}
        if session_id:
            message["sessionId"] = session_id
        os.write(self._to_child, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._read()
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def _read(self) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            chunk = os.read(self._from_child, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        os.close(self._to_child)
        os.close(self._from_child)


def _wait_http(url: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=1.0):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{url} did not answer within {timeout_s:.0f} s") from None
            time.sleep(0.2)


def _click(devtools: _DevTools, session: str, x: float, y: float) -> None:
    """A left click at page coordinates (e.g. on the time panel's ruler, to pick the time shown)."""
    devtools.call("Input.dispatchMouseEvent", session, type="mouseMoved", x=x, y=y)  # egui needs the hover first
    time.sleep(0.3)
    for kind in ("mousePressed", "mouseReleased"):
        devtools.call("Input.dispatchMouseEvent", session, type=kind, x=x, y=y, button="left", clickCount=1)


def _playing_blueprint(path: Path, scenario: str, fps: float) -> Path:
    """The recording's layout with the `step` timeline playing from step 0 at `fps` steps per second, as .rbl.

    The viewer offers no "current time" in a blueprint (and ignored a loop selection when this was
    written), so a slow playback from the start is how a picture of an early moment is taken.
    """
    import rerun.blueprint as rrb
    from mindcavs_proto import load_scenario

    from .content import APPLICATION_ID, TIMELINE_STEP, blueprint

    panel = rrb.TimePanel(state="expanded", timeline=TIMELINE_STEP, play_state="playing", loop_mode="off", fps=fps)
    blueprint(load_scenario(scenario), time_panel=panel).save(APPLICATION_ID, path)
    return path


def screenshot(
    recording: Path,
    out: Path,
    *,
    width: int = 1600,
    height: int = 1000,
    settle_s: float = 25.0,
    chromium: str | None = None,
    rerun: str | None = None,
    clicks: tuple[tuple[float, float], ...] = (),
    play_fps: float | None = None,
    scenario: str = "S1",
) -> Path:
    """Render `recording` in the web viewer and write a PNG to `out`; returns `out`.

    The viewer shows the end of the recording unless `play_fps` is given: then the layout of `scenario`
    is loaded with the step timeline playing from step 0 at `play_fps` steps per wall second, so the
    picture shows about step `play_fps * settle_s`. `clicks` are page coordinates clicked once drawn.
    """
    chromium = chromium or shutil.which("chromium") or shutil.which("chromium-browser") or "chromium"
    rerun = rerun or str(Path(sys.executable).with_name("rerun"))
    web_port, grpc_port = _free_port(), _free_port()
    profile = tempfile.mkdtemp(prefix="mindcavs-chromium-")
    files = [str(recording)]
    if play_fps is not None:
        files.append(str(_playing_blueprint(Path(profile) / "playing.rbl", scenario, play_fps)))
    viewer = subprocess.Popen(
        [rerun, *files, "--web-viewer", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
         "--bind", "127.0.0.1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "BROWSER": "true"},  # the CLI may try to open a browser itself; make that a no-op
    )
    devtools = None
    try:
        base = f"http://127.0.0.1:{web_port}"
        _wait_http(base, 30.0)
        grpc = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        url = f"{base}/?url={grpc}&renderer=webgl"
        devtools = _DevTools(chromium, [
            "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
            "--disable-background-networking", "--disable-component-update", "--no-first-run",
            f"--user-data-dir={profile}", f"--window-size={width},{height}", "about:blank",
        ])
        target = devtools.call("Target.createTarget", url="about:blank")["targetId"]
        session = devtools.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        devtools.call("Emulation.setDeviceMetricsOverride", session, width=width, height=height,
                      deviceScaleFactor=1, mobile=False)
        devtools.call("Page.enable", session)
        devtools.call("Page.navigate", session, url=url)
        time.sleep(settle_s)  # the wasm viewer compiles, connects and lays out; there is no "drawn" event to wait for
        for x, y in clicks:
            _click(devtools, session, x, y)
            time.sleep(2.0)
        shot = devtools.call("Page.captureScreenshot", session, format="png")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(base64.b64decode(shot["data"]))
        return out
    finally:
        if devtools is not None:
            devtools.close()
        try:
            os.killpg(viewer.pid, signal.SIGTERM)
            viewer.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()
        shutil.rmtree(profile, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rerun_bridge.screenshot", description=__doc__)
    parser.add_argument("recording", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=1000)
    parser.add_argument("--click", action="append", default=[], metavar="X,Y",
                        help="click at page coordinates after loading (repeatable), e.g. on the time ruler")
    parser.add_argument("--play-fps", type=float, help="play the step timeline from 0 at this rate instead of showing "
                        "the end (the picture shows about step play_fps * settle_s)")
    parser.add_argument("--scenario", default="S1", help="scenario of the recording (layout for --play-fps)")
    parser.add_argument("--settle-s", type=float, default=25.0, help="wall time to let the viewer load and draw")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    path = screenshot(args.recording, args.out, width=args.width, height=args.height, settle_s=args.settle_s,
                      clicks=tuple(tuple(float(c) for c in xy.split(",")) for xy in args.click),
                      play_fps=args.play_fps, scenario=args.scenario)
    log.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
