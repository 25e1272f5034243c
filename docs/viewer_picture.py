"""Screenshot of the rerun web viewer (``docs/images/viewer.png``) in headless Chromium.

Needs Debian's ``chromium`` package (``apt-get install chromium``) and the ``websockets`` package (in
.venv already, pulled in by mujoco-studio; not a requirement of twin itself). Chromium's own
``--screenshot`` fires at the page's load event, before the viewer's wasm has started and the recording
has streamed in; so this drives Chromium over its DevTools protocol instead: open the URL, wait, capture.
WebGL runs on SwiftShader (software), so give it time.

The docs' picture (a finished recording, served by rerun's own CLI):

    twin demo --seed 1 --parts 8 --max-picks 4 --out out/viewer
    .venv/bin/rerun --serve-web --web-viewer-port 9090 --port 9876 out/viewer/demo.rrd &
    .venv/bin/python docs/viewer_picture.py \\
        'http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy' docs/images/viewer.png --wait 300

A live run instead: start it with ``--view`` (``twin run ... --backend serial --camera sim --time-scale 1
--view`` paces it to the wall clock, so it is still running when the browser has caught up) and pass the
URL it prints. On 2 busy cores the software-rendered viewer needs minutes to take in a recording.
"""

from __future__ import annotations

import argparse
import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect


def _page_socket(port: int, timeout_s: float = 30.0) -> str:
    """The DevTools websocket of Chromium's first page, once Chromium answers."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit(f"chromium did not open its DevTools port {port} in {timeout_s:.0f} s")
        time.sleep(0.5)


def screenshot(url: str, out: Path, *, width: int, height: int, wait_s: float, port: int = 9333) -> None:
    """Open ``url`` in headless Chromium, wait ``wait_s`` [s], write a PNG of the window to ``out``."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("no chromium on PATH: apt-get install chromium")
    with tempfile.TemporaryDirectory() as profile:
        browser = subprocess.Popen(
            [
                exe,
                "--headless",
                "--no-sandbox",  # root in a container
                "--enable-unsafe-swiftshader",  # WebGL without a GPU
                "--use-angle=swiftshader",
                "--hide-scrollbars",
                f"--window-size={width},{height}",
                f"--remote-debugging-port={port}",
                f"--user-data-dir={profile}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            with connect(_page_socket(port), max_size=None) as ws:
                ids = iter(range(1, 1_000_000))

                def call(method: str, **params) -> dict:
                    i = next(ids)
                    ws.send(json.dumps({"id": i, "method": method, "params": params}))
                    while True:
                        msg = json.loads(ws.recv())
                        if msg.get("id") == i:
                            return msg.get("result", {})

                call(
                    "Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False
                )
                call("Page.navigate", url=url)
                time.sleep(wait_s)  # the viewer loads, connects and draws the recording as it streams in
                png = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
        finally:
            browser.terminate()
            browser.wait(timeout=30)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    print(f"{out}: {len(png)} bytes")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("url", help="the web viewer URL `twin run --view` printed")
    p.add_argument("out", type=Path, help="PNG to write")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=900)
    p.add_argument("--wait", type=float, default=40.0, help="seconds between opening the page and the capture")
    args = p.parse_args()
    screenshot(args.url, args.out, width=args.width, height=args.height, wait_s=args.wait)


if __name__ == "__main__":
    main()
