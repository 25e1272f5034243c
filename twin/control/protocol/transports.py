"""The cabinet end of a byte link: a TCP listener on loopback (pyserial ``socket://``) or a pty pair.

Both offer the same small interface to the emulator: ``read(timeout)`` returns the bytes that came in
(b"" when none), ``write(data)``, ``drop_client()`` (pull the plug), ``close()``, ``url`` (what the
host opens), and ``events``: "connected" / "disconnected" notices the emulator takes in order.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import time
import tty

from twin.errors import ConfigError, SerialLinkError

CONNECTED = "connected"
DISCONNECTED = "disconnected"


class SocketTransport:
    """One host at a time on a TCP port of 127.0.0.1; a second host is refused (closed at once), like a
    serial port that is already open.

    Args:
        host: Must be a loopback name; the cabinet emulator never listens beyond this machine.
        port: TCP port (0 = any free one).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        if host not in ("127.0.0.1", "localhost"):
            raise ConfigError(f"the emulator listens on loopback only; got host {host!r} (use 127.0.0.1)")
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind(("127.0.0.1", port))
        except OSError as exc:
            self.listener.close()
            raise SerialLinkError(f"cannot listen on 127.0.0.1:{port}: {exc} (is another emulator running?)") from None
        self.listener.listen(1)
        self.listener.setblocking(False)
        self.client: socket.socket | None = None
        self.events: list[str] = []
        self.url = f"socket://127.0.0.1:{self.listener.getsockname()[1]}"

    def read(self, timeout: float) -> bytes:
        watch = [self.listener] + ([self.client] if self.client else [])
        ready, _, _ = select.select(watch, [], [], max(0.0, timeout))
        if self.listener in ready:
            conn, _ = self.listener.accept()
            if self.client is None:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small frames, no Nagle delay
                self.client = conn
                self.events.append(CONNECTED)
                return b""
            conn.close()  # busy
        if self.client is not None and self.client in ready:
            try:
                data = self.client.recv(4096)
            except OSError:
                data = b""
            if not data:
                self.drop_client()
            return data
        return b""

    def write(self, data: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.sendall(data)
        except OSError:
            self.drop_client()

    def drop_client(self) -> None:
        """Close the host's connection (the host's next read or write fails)."""
        if self.client is not None:
            self.client.close()
            self.client = None
            self.events.append(DISCONNECTED)

    def close(self) -> None:
        self.drop_client()
        self.listener.close()


class PtyTransport:
    """A pseudo-terminal pair; the host opens ``url`` (the slave device, /dev/pts/N) like a serial port.

    The emulator keeps the slave open too, in raw mode (no echo, no line editing), so the settings
    stay and a host may close and reopen the port; as on a real UART, the cabinet cannot tell that
    the host went away (its watchdog can).
    """

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.url = os.ttyname(self.slave)
        self.closed = False
        self.events: list[str] = []

    def read(self, timeout: float) -> bytes:
        if self.closed:
            time.sleep(max(0.0, timeout))
            return b""
        ready, _, _ = select.select([self.master], [], [], max(0.0, timeout))
        if not ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except OSError:  # EAGAIN, EINTR, or EIO while nothing holds the slave
            return b""

    def write(self, data: bytes) -> None:
        if self.closed:
            return
        with contextlib.suppress(OSError):  # nobody reads the port: bytes are lost, as on an unplugged cable
            os.write(self.master, data)

    def drop_client(self) -> None:
        """Unplug: the pty disappears and the host's reads and writes fail."""
        if not self.closed:
            self.close()
            self.events.append(DISCONNECTED)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            for fd in (self.master, self.slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
