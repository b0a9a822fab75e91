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
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse

from recorder.episode_files import write_rrd
from tools.browser import HeadlessChromium, find_chromium, stop, wait_http
from tools.net import free_port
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run directory (holds episodes/)")
    p.add_argument("--episode", type=int, default=None, help="episode number (default: last successful actor one)")
    p.add_argument("--source", default=None, help="actor-N or evaluator (default: any)")
    p.add_argument("--out", default="docs/viewer.png", help="PNG to write")
    p.add_argument("--wait", type=float, default=30, help="seconds to let the viewer load and draw")
    p.add_argument("--size", default="1600,1000", help="viewport size W,H in pixels")
    args = p.parse_args(argv)

    if find_chromium() is None:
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
        width, height = map(int, args.size.split(","))
        browser = HeadlessChromium(viewer, f"{tmp}/browser", (width, height), log)
        # The viewer loads wasm and streams the recording in; --virtual-time-budget does not
        # advance that, so wait in real time.
        time.sleep(args.wait)
        if server.poll() is not None:
            raise RuntimeError(f"rerun exited early (code {server.returncode}); its output is above")
        shot = browser.screenshot()
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "wb") as f:
            f.write(shot)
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
        if browser is not None:
            browser.close()
        stop(server)
        log.close()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
