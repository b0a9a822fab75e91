"""The live view (``make run ARGS=--web``): Rerun's web viewer on loopback, with the run's curves
and its newest test episode while the run trains, as headless Chromium sees it."""
import io
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import psutil
import pytest
from PIL import Image

from bench.recovery import start_launcher, wait_for_first_epoch
from launcher.web import page_url
from tests.helpers import ROOT, free_port, tail
from tools.browser import HeadlessChromium, find_chromium


def free_port_pair() -> int:
    """A port whose successor is free too (the page and the viewer's gRPC proxy)."""
    for _ in range(50):
        port = free_port()
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port + 1))
            except OSError:
                continue
        return port
    raise AssertionError("no two free ports in a row")


def what_it_shows(shot: Image.Image) -> dict:
    """Coarse facts of a screenshot of the viewer's light theme, inside its views (the side
    panels and the top bar left out): coloured pixels are plotted curves and their legends (the
    viewer's own chrome there is grey); dark ones are an episode's frames or goal (the empty
    views are white, their text small)."""
    pixels = np.asarray(shot, dtype=np.int16)
    height, width, _ = pixels.shape
    views = pixels[40:int(height * 0.72), int(width * 0.13):int(width * 0.81)]
    spread = views.max(axis=2) - views.min(axis=2)
    return {"curve_pixels": int((spread > 80).sum()), "dark_pixels": int((views.max(axis=2) < 60).sum())}


@pytest.mark.live
def test_the_live_view_shows_the_curves_and_a_test_episode_while_the_run_trains(tmp_path):
    if find_chromium() is None:
        # CI (.ci/run sets TGS_CI) must look: a missing browser is a failure there.
        assert not os.environ.get("TGS_CI"), "chromium is missing in CI (make test installs it with apt: make web-tool)"
        pytest.skip("no chromium here (make web-tool installs it with apt)")
    web = free_port_pair()
    run_dir = str(tmp_path / "run")
    launcher = start_launcher(run_dir, free_port(), [
        # A budget the test outlasts: stopped (Ctrl-C) once the view was seen.
        "--task", "stacking-2", "--total-steps", "400000", "--epoch-steps", "8000", "--test-steps", "300",
        "--min-replay", "300", "--web", str(web)], str(tmp_path / "launcher.out"))
    browser = None
    try:
        wait_for_first_epoch(launcher, run_dir, 180)
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as reply:
            assert b"<html" in reply.read().lower()
        # Loopback only: Rerun's own default is every interface.
        viewer_ports = listening_on(web, web + 1)
        assert {a.ip for a in viewer_ports} == {"127.0.0.1"} and len(viewer_ports) == 2, viewer_ports
        browser = HeadlessChromium(page_url(web, web + 1), str(tmp_path / "chromium"))
        # Software WebGL redraws on the CPU beside the run: under other load (two training runs
        # beside it) the page once showed nothing yet after 150 s.
        deadline, seen = time.monotonic() + 240, {}
        while time.monotonic() < deadline:  # the page loads, then takes in what the proxy kept
            time.sleep(5)
            shot = Image.open(io.BytesIO(browser.screenshot())).convert("RGB")
            seen = what_it_shows(shot)
            if seen["curve_pixels"] > 300 and seen["dark_pixels"] > 8000:
                break
        shot.save(tmp_path / "live-view.png")
        assert launcher.poll() is None, "the run was over before the view showed it (training, not a replay)"
        assert seen["curve_pixels"] > 300, f"no curves in the live view: {seen}; see {tmp_path / 'live-view.png'}"
        assert seen["dark_pixels"] > 8000, f"no test episode in the live view: {seen}; see {tmp_path / 'live-view.png'}"
    finally:
        if browser is not None:
            browser.close()
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
        try:
            code = launcher.wait(timeout=120)
        finally:
            if launcher.poll() is None:
                launcher.kill()
                launcher.wait()
    assert code in (0, 130), tail(str(tmp_path / "launcher.out"), 30)
    assert not listening_on(web, web + 1), "the viewer outlived the run"


def listening_on(*ports) -> set:
    return {c.laddr for c in psutil.net_connections("tcp") if c.status == psutil.CONN_LISTEN and c.laddr.port in ports}


def test_a_taken_port_or_a_second_viewer_is_refused_before_anything_is_written(tmp_path):
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        port = taken.getsockname()[1]
        for flags, message in ((["--web", str(port)], f"port {port} on 127.0.0.1 is taken"),
                               (["--web", str(free_port_pair()), "--rerun-connect", "rerun+http://127.0.0.1:9/proxy"],
                                "--web and --rerun-connect")):
            run_dir = tmp_path / f"run{len(flags)}"
            result = subprocess.run([sys.executable, "-m", "launcher", "--run-dir", str(run_dir), *flags],
                                    capture_output=True, text=True, timeout=120, cwd=ROOT)
            assert result.returncode != 0 and message in result.stderr, result.stderr
            assert not run_dir.exists()  # no run directory a later run would take for one to continue
    finally:
        taken.close()


@pytest.mark.live
def test_a_test_episode_goes_to_the_live_view_as_one_column_of_frames_on_both_timelines(tmp_path):
    """The live view's newest test episode (launcher/curves.py), written to a file instead of a
    viewer: every frame once, at the run's env_steps and at its own step, pixels unchanged."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from launcher.curves import TEST_EPISODE, TrainingCurves

    curves = TrainingCurves(str(tmp_path), "live", connect_url="rerun+http://127.0.0.1:9/proxy", live_episodes=True)
    path = str(tmp_path / "live.rrd")
    curves.live.set_sinks(rr.FileSink(path))
    curves.steps = 12_345
    frames = np.random.default_rng(0).integers(0, 256, size=(7, 16, 16), dtype=np.uint8)
    curves.test_episode({"fields": {"epoch": 3, "target": "2-tee", "success": True, "reason": "success", "OR": 1.0},
                         "goal": frames[-1], "frames": frames, "actions": np.zeros(7, np.int64)})
    curves.close()
    got = {}
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == f"/{TEST_EPISODE}/scene" and "Image:buffer" in batch.schema.names and "step" in batch.schema.names:
            for env_steps, step, buffer in zip(batch.column("env_steps").to_pylist(), batch.column("step").to_pylist(),
                                               batch.column("Image:buffer").to_pylist()):
                assert env_steps == 12_345
                got[step] = np.frombuffer(bytes(buffer[0]), np.uint8).reshape(16, 16)
    assert sorted(got) == list(range(7))
    assert all((got[i] == frames[i]).all() for i in range(7))
