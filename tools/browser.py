"""Headless Chromium on one page of this machine, screenshots over the DevTools protocol.

Used by ``tools.viewer_screenshot`` (docs/viewer.png) and the live view's test. Software
WebGL (SwiftShader: the Rerun viewer renders with no GPU; ``--use-gl=swiftshader`` fails);
every host name but 127.0.0.1 fails to resolve, so the page reaches nothing beyond loopback.
Chromium leads its own process group, ended with it (renderer and GPU helpers included).

Needs Chromium: ``apt-get install -y --no-install-recommends chromium fonts-liberation``
(``make web-tool``).
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import time
import urllib.parse
import urllib.request

from tools.net import free_port


def find_chromium() -> str | None:
    return next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)


def wait_http(url: str, timeout: float) -> bytes:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.read()
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing answered at {url} within {timeout:.0f} s")
            time.sleep(0.3)


class WebSocket:
    """Just enough of RFC 6455 for DevTools: text frames, client masking, fragmented replies."""

    def __init__(self, url: str):
        u = urllib.parse.urlparse(url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=60)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {u.path} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the connection during the handshake")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"websocket handshake refused: {head.splitlines()[0]!r}")
        self.buf = head.split(b"\r\n\r\n", 1)[1]  # frames may arrive right behind the headers

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the websocket")
            self.buf += chunk
        data, self.buf = self.buf[:n], self.buf[n:]
        return data

    def send(self, text: str) -> None:
        payload = text.encode()
        n = len(payload)
        size = struct.pack("B", 0x80 | n) if n < 126 else (
            struct.pack(">BH", 0x80 | 126, n) if n < 1 << 16 else struct.pack(">BQ", 0x80 | 127, n))
        mask = os.urandom(4)  # servers must reject unmasked client frames
        self.sock.sendall(b"\x81" + size + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def recv(self) -> str:
        message = b""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            if b0 & 0x0F == 0x8:
                raise ConnectionError("DevTools closed the websocket")
            if b0 & 0x0F in (0x0, 0x1, 0x2):  # skip pings/pongs; concatenate continuation frames
                message += payload
                if b0 & 0x80:
                    return message.decode()

    def call(self, method: str, params: dict | None = None) -> dict:
        self.last_id = msg_id = getattr(self, "last_id", 0) + 1
        self.send(json.dumps({"id": msg_id, "method": method, "params": params or {}}))
        while True:  # events (no id) and other replies are not needed here
            reply = json.loads(self.recv())
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})


def stop(proc: subprocess.Popen | None) -> None:
    # Each child leads its own process group (start_new_session): signal that group by its
    # id, which takes Chromium's renderer and GPU helpers along and nothing else.
    if proc is None or proc.poll() is not None:
        return
    for sig, grace in ((signal.SIGTERM, 5), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
            proc.wait(grace)
            return
        except ProcessLookupError:
            return
        except subprocess.TimeoutExpired:
            pass


class HeadlessChromium:
    """Chromium showing ``url`` in a ``size`` viewport; ``home``: where it writes its profile
    (a directory of its own); ``log``: a file for its output."""

    def __init__(self, url: str, home: str, size: tuple[int, int] = (1600, 1000), log=None):
        chromium = find_chromium()
        if chromium is None:
            raise RuntimeError("chromium not found; install it: apt-get install chromium fonts-liberation")
        os.makedirs(home, exist_ok=True)
        env = dict(os.environ, HOME=home, XDG_CONFIG_HOME=f"{home}/config", XDG_DATA_HOME=f"{home}/data",
                   XDG_CACHE_HOME=f"{home}/cache")
        debug = free_port()
        self.proc = subprocess.Popen(
            [chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--window-size={size[0]},{size[1]}", f"--remote-debugging-port={debug}",
             "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1", "--no-first-run",
             f"--user-data-dir={home}/chromium", url],
            env=env, stdout=log or subprocess.DEVNULL, stderr=log or subprocess.DEVNULL, start_new_session=True)
        try:
            pages = json.loads(wait_http(f"http://127.0.0.1:{debug}/json", 30))
            page = next(t for t in pages if t["type"] == "page")
            self.devtools = WebSocket(page["webSocketDebuggerUrl"])
            # Headless --window-size leaves a shorter viewport (1600x857 for 1600,1000): set it exactly.
            self.devtools.call("Emulation.setDeviceMetricsOverride",
                               {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False})
        except BaseException:
            stop(self.proc)
            raise

    def screenshot(self) -> bytes:
        """The page now, as PNG bytes."""
        if self.proc.poll() is not None:
            raise RuntimeError(f"chromium exited early (code {self.proc.returncode})")
        return base64.b64decode(self.devtools.call("Page.captureScreenshot", {"format": "png"})["data"])

    def close(self) -> None:
        stop(self.proc)

    def __enter__(self) -> "HeadlessChromium":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
