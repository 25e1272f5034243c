"""Where a rerun recording goes: an .rrd file, a live viewer, or both.

- :func:`start_recording`: an .rrd file (headless), or a spawned native viewer.
- :func:`start_live`: a live operator view while the cell runs: the native viewer when there is a display
  (``DISPLAY`` / ``WAYLAND_DISPLAY``), otherwise a web viewer served from this process (its URL in
  :attr:`LiveView.url`), optionally also saved to an .rrd file. The servers live as long as the process.

Every recording starts with the ``cell`` space (the robot base frame, z up).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import rerun as rr

from twin.errors import ConfigError, OutputError

#: Ports tried first (rerun's own defaults), so the URL stays the same between runs; a free one if taken.
GRPC_PORT = 9876
WEB_PORT = 9090
#: How long a spawned viewer may take to listen [s], and then to open its window before it is checked [s].
VIEWER_START_S = 30.0
VIEWER_SETTLE_S = 1.5


@dataclass(frozen=True)
class LiveView:
    """A recording that a viewer shows while it is written.

    Attributes:
        rec: The recording to log to.
        kind: "native" (a viewer window spawned on the display) or "web" (a web viewer served here).
        url: What to open: the web viewer's address, or the gRPC address the native viewer listens on.
        path: The .rrd file it is also saved to (None: live only).
    """

    rec: rr.RecordingStream
    kind: str
    url: str
    path: Path | None = None

    def describe(self) -> str:
        """One line for the operator: where to look."""
        if self.kind == "web":
            return f"live view: open {self.url} in a browser"
        return f"live view: rerun viewer window, listening on {self.url}"


def has_display(environ: dict[str, str] | None = None) -> bool:
    """Whether a native viewer window can be opened: an X11 or Wayland display is set."""
    env = os.environ if environ is None else environ
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def start_recording(app_id: str = "twin", *, path: Path | None = None, spawn: bool = False) -> rr.RecordingStream:
    """A recording that goes to an .rrd file (``path``), a spawned native viewer (``spawn``), or both."""
    if spawn:
        return start_live(app_id, path=path, native=True).rec
    rec = rr.RecordingStream(app_id)
    if path is not None:
        try:
            rec.set_sinks(_file_sink(path))
        except RuntimeError as exc:  # rerun opens the file here
            raise OutputError(f"cannot write rerun recording {path}: {exc}") from exc
    _start_cell(rec)
    return rec


def start_live(
    app_id: str,
    *,
    path: Path | None = None,
    native: bool | None = None,
    grpc_port: int | None = None,
    web_port: int | None = None,
) -> LiveView:
    """A recording shown live: in a native viewer (``native``; default: when :func:`has_display`) or in a
    web viewer served from this process, and also saved to ``path`` when given.

    Args:
        app_id: The rerun application id (blueprints are kept per application).
        path: Also write the recording to this .rrd file.
        native: Force the native viewer (True) or the web viewer (False).
        grpc_port: Port of the gRPC stream (default 9876). Native: the viewer's port (a viewer already there
            is reused). Web: the server's port, a free one when taken (0: any free port).
        web_port: Port of the web viewer's HTTP server (default 9090, or a free one; 0: any free port).
    """
    native = has_display() if native is None else native
    rec = rr.RecordingStream(app_id)
    sinks: list = [_file_sink(path)] if path is not None else []  # checked before a viewer is started
    if native:  # a viewer already listening on the port is reused (rerun's spawn): one window for all runs
        grpc = GRPC_PORT if grpc_port is None else grpc_port
        grpc_url = _grpc_url(grpc)
        _spawn_viewer(grpc)
        sinks.append(rr.GrpcSink(grpc_url))
    else:
        grpc = _port(GRPC_PORT if grpc_port is None else grpc_port)
        grpc_url = _grpc_url(grpc)
        sinks.append(rr.GrpcServerSink(port=grpc))  # binds in set_sinks below
    try:
        rec.set_sinks(*sinks)
    except RuntimeError as exc:  # rerun opens the file and binds the gRPC server's port here
        saved = f" or write {path}" if path is not None else ""
        raise ConfigError(f"cannot stream the rerun recording on port {grpc}{saved}: {exc}") from exc
    url = grpc_url
    if not native:
        web = _port(WEB_PORT if web_port is None else web_port)
        try:
            rr.serve_web_viewer(web_port=web, open_browser=False, connect_to=grpc_url)
        except RuntimeError as exc:
            raise ConfigError(f"cannot serve the rerun web viewer on port {web}: {exc}") from exc
        url = f"http://127.0.0.1:{web}/?url={urllib.parse.quote(grpc_url, safe='')}"
    _start_cell(rec)
    return LiveView(rec, "native" if native else "web", url, Path(path) if path is not None else None)


def _grpc_url(port: int) -> str:
    """The address a viewer on this machine connects to (the servers listen on every interface)."""
    return f"rerun+http://127.0.0.1:{port}/proxy"


def _start_cell(rec: rr.RecordingStream) -> None:
    rec.log("cell", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def _file_sink(path: Path) -> rr.FileSink:
    """A file sink for ``path``, its folder made; an unwritable place is an OutputError here, not later."""
    try:
        Path(path).absolute().parent.mkdir(parents=True, exist_ok=True)
        Path(path).open("ab").close()
        return rr.FileSink(str(path))
    except (OSError, RuntimeError) as exc:
        raise OutputError(f"cannot write rerun recording {path}: {exc}") from exc


def _port(preferred: int) -> int:
    """``preferred`` if it is free on every interface, else a free port (0 always asks for one): rerun's
    own "free port instead" does not say which port it took, and the URL must name it."""
    for port in (preferred, 0) if preferred else (0,):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            # as the servers bind: a closed server's connections in TIME_WAIT do not make the port taken
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("", port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise ConfigError("no free TCP port for the rerun viewer")


def _viewer_executable() -> str | None:
    """The ``rerun`` next to this Python (a venv's bin/, on PATH or not), else the one on PATH."""
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(here) if here.is_file() else shutil.which("rerun")


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
    except OSError:
        return False
    return True


def _spawn_viewer(port: int) -> None:
    """Start the native viewer listening on ``port`` (or reuse the one already there).

    Started here rather than with ``rr.spawn``: the viewer outlives the run, and it must not hold the
    command's stdout/stderr open (``twin demo --view | tee log`` would wait for the window to close) nor
    fill the operator's terminal with its log; that goes to a file, whose last line is the error when the
    viewer cannot start.
    """
    if _listening(port):
        return
    exe = _viewer_executable()
    if exe is None:
        raise ConfigError("no `rerun` viewer executable: install rerun-sdk into this environment")
    log = Path(tempfile.gettempdir()) / f"twin-rerun-viewer-{port}.log"
    try:
        with open(log, "wb") as out:
            viewer = subprocess.Popen(
                [exe, f"--port={port}", "--memory-limit=75%", "--expect-data-soon"],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=out,
                start_new_session=True,  # a Ctrl-C meant for the cell does not close the window
                env={**os.environ, "RERUN_APP_ONLY": "true"},  # skips the viewer's first-run prompts
            )
    except OSError as exc:
        raise ConfigError(f"cannot start the rerun viewer {exe}: {exc}") from exc
    deadline = time.monotonic() + VIEWER_START_S
    while not _listening(port) and viewer.poll() is None:
        if time.monotonic() > deadline:
            raise ConfigError(
                f"the rerun viewer did not listen on port {port} within {VIEWER_START_S:.0f} s (log: {log})"
            )
        time.sleep(0.1)
    # it listens before it opens its window: one that cannot (no X server, no usable GPU) exits a moment later
    time.sleep(VIEWER_SETTLE_S)
    if viewer.poll() is not None:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        display = os.environ.get("WAYLAND_DISPLAY") or os.environ.get("DISPLAY")
        raise ConfigError(
            f"the rerun viewer could not open a window on display {display!r}: {lines[-1] if lines else 'no message'}"
            f" (log: {log}); unset DISPLAY/WAYLAND_DISPLAY to get the web viewer instead"
        )
