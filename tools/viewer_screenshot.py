"""Screenshot the Rerun web viewer with one episode of a run open (docs/viewer.png).

    python -m tools.viewer_screenshot --run RUN_DIR --out docs/viewer.png
    python -m tools.viewer_screenshot --run RUN_DIR --source actor-0 --episode 785 --out ep.png --wait 45

Without --episode it takes the last successful actor episode in ``episodes/index.jsonl``.
It writes that episode as a recording of its own (from MCAP, as ``tools.view --save``
does), serves it and ``episode.rbl`` with ``rerun --serve-web``, opens
the viewer in headless Chromium (software WebGL via SwiftShader), waits --wait seconds of
real time and captures the page over the DevTools protocol. Both processes and their temp
home dirs are removed afterwards, also on error or Ctrl-C. Everything listens on 127.0.0.1.

Needs Chromium: ``apt-get install -y --no-install-recommends chromium fonts-liberation``.
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request

from recorder.episode_files import write_rrd
from tools.view import episode_arrays, find_episode


def pick_episode(episodes: str, source: str | None, episode: int | None) -> dict:
    with open(os.path.join(episodes, "index.jsonl")) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    if episode is not None:
        rows = [r for r in rows if r["episode"] == episode and source in (None, r["source"])]
    else:  # a successful actor episode long enough to show a built structure and plots
        rows = [r for r in rows if r["role"] == "actor" and r["success"] and r["length"] >= 8
                and source in (None, r["source"])]
    if not rows:
        raise SystemExit(f"error: no matching episode in {episodes}/index.jsonl")
    return rows[-1]


def free_port() -> int:
    # Ask the kernel for an unused port; the tiny race until the server binds it is acceptable.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run directory (holds episodes/)")
    p.add_argument("--episode", type=int, default=None, help="episode number (default: last successful actor one)")
    p.add_argument("--source", default=None, help="actor-N or evaluator (default: any)")
    p.add_argument("--out", default="docs/viewer.png", help="PNG to write")
    p.add_argument("--wait", type=float, default=30, help="seconds to let the viewer load and draw")
    p.add_argument("--size", default="1600,1000", help="viewport size W,H in pixels")
    args = p.parse_args(argv)

    chromium = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)
    if chromium is None:
        raise SystemExit("error: chromium not found; install it: apt-get install chromium fonts-liberation")
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if rerun is None:
        raise SystemExit("error: the rerun CLI (rerun-sdk) is not installed in this environment")
    episodes = os.path.join(args.run, "episodes")
    entry = pick_episode(episodes, args.source, args.episode)
    blueprint = os.path.join(episodes, "episode.rbl")
    print(f"{entry['source']} episode {entry['episode']}: {entry['target']}, {entry['reason']}, "
          f"length {entry['length']}, return {entry['return']}")

    # SIGTERM should clean up like Ctrl-C does (the finally block below).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    tmp = tempfile.mkdtemp(prefix="viewer-shot-")
    # Both programs write settings, caches and analytics ids under the home directory.
    env = dict(os.environ, HOME=tmp, XDG_CONFIG_HOME=f"{tmp}/config", XDG_DATA_HOME=f"{tmp}/data",
               XDG_CACHE_HOME=f"{tmp}/cache")
    server = browser = None
    log = open(os.path.join(tmp, "processes.log"), "w")
    started = time.monotonic()
    try:
        subprocess.run([rerun, "analytics", "disable"], env=env, stdout=log, stderr=log, check=False)
        rrd = os.path.join(tmp, "episode.rrd")
        found = find_episode(episodes, entry["source"], entry["episode"])
        frames, goal, actions, rewards, q, names = episode_arrays(found)
        write_rrd(rrd, f"{found['meta']['run']}-{entry['source']}-ep{entry['episode']}", found["meta"], frames, goal,
                  actions, rewards, q, names)
        web, grpc, debug = free_port(), free_port(), free_port()
        cmd = [rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc), rrd]
        server = subprocess.Popen(cmd + ([blueprint] if os.path.exists(blueprint) else []),
                                  env=env, stdout=log, stderr=log, start_new_session=True)
        wait_http(f"http://127.0.0.1:{web}/", 30)
        viewer = f"http://127.0.0.1:{web}/?url=" + urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        # SwiftShader gives WebGL without a GPU (--use-gl=swiftshader fails); the resolver
        # rule keeps the page from reaching anything but loopback.
        browser = subprocess.Popen(
            [chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             f"--window-size={args.size}", f"--remote-debugging-port={debug}",
             "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1", "--no-first-run",
             f"--user-data-dir={tmp}/chromium", viewer],
            env=env, stdout=log, stderr=log, start_new_session=True)
        pages = json.loads(wait_http(f"http://127.0.0.1:{debug}/json", 30))
        page = next(t for t in pages if t["type"] == "page")
        devtools = WebSocket(page["webSocketDebuggerUrl"])
        # Headless --window-size leaves a shorter viewport (1600x857 for 1600,1000): set it exactly.
        width, height = map(int, args.size.split(","))
        devtools.call("Emulation.setDeviceMetricsOverride",
                      {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        # The viewer loads wasm and streams the recording in; --virtual-time-budget does not
        # advance that, so wait in real time.
        time.sleep(args.wait)
        for name, proc in (("rerun", server), ("chromium", browser)):
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited early (code {proc.returncode}); its output is above")
        shot = devtools.call("Page.captureScreenshot", {"format": "png"})
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "wb") as f:
            f.write(base64.b64decode(shot["data"]))
        print(f"wrote {args.out} in {time.monotonic() - started:.0f} s")
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception:
        log.flush()  # the two programs' output usually says what went wrong
        with open(log.name) as f:
            sys.stderr.write(f.read()[-4000:])
        raise
    finally:
        stop(browser)
        stop(server)
        log.close()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
