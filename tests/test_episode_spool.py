"""The episode spool: a source's episode logs outlive its process, and a restarted source
answers the recorder for its predecessor's (common/episode_spool.py)."""
import os
import time

import numpy as np
import pytest

from common import wire
from common.bus import open_bus
from common.config import TrainConfig
from common.environment_loop import EpisodeResult
from common.episode_spool import MAX_PREDECESSORS, SEGMENT, EpisodeSender, EpisodeSpool, capacity, spooled_claims
from recorder.episode_files import read_index
from recorder.service import Recorder
from tests.helpers import free_port, running_hub, wait_for


def test_the_spool_keeps_its_last_episodes_and_names_its_predecessors(tmp_path):
    first = EpisodeSpool(str(tmp_path), start=1, keep=10, segment=4, keep_s=0)  # by count alone here
    for episode in range(25):
        first.append(episode, b"one-%d" % episode)
    first.close()
    files = sorted(os.listdir(tmp_path))
    assert files == ["1-000000012.spool", "1-000000016.spool", "1-000000020.spool", "1-000000024.spool"]
    assert first.read(1, 0, 100) == [b"one-%d" % e for e in range(12, 25)]  # at least keep, whole files
    # a record cut short by a kill ends its file; what came before it stays
    with open(tmp_path / "1-000000024.spool", "ab") as f:
        f.write(b"\x19\x00\x00\x00\x00\x00\x00\x00\xff\xff")
    second = EpisodeSpool(str(tmp_path), start=2, keep=10, segment=4, keep_s=0)
    assert second.predecessors == [[1, 12, 24]]
    assert second.read(1, 20, 22) == [b"one-20", b"one-21", b"one-22"] and second.read(2, 0, 5) == []
    for episode in range(6):  # its own episodes push the predecessor's out, oldest first
        second.append(episode, b"two-%d" % episode)
    assert second.predecessors == [[1, 20, 24]]
    for episode in range(6, 12):
        second.append(episode, b"two-%d" % episode)
    assert second.predecessors == [] and second.read(1, 0, 100) == []
    second.close()
    with pytest.raises(ValueError, match="keep"):
        EpisodeSpool(str(tmp_path), start=3, keep=0)


def test_the_spool_keeps_every_episode_of_its_last_minute_up_to_its_capacity(tmp_path):
    now = [1000.0]
    spool = EpisodeSpool(str(tmp_path), start=1, keep=10, segment=4, keep_s=60, clock=lambda: now[0])
    for episode in range(30):  # 30 in one second: more than keep, all young
        spool.append(episode, b"%d" % episode)
    assert spool.read(1, 0, 100) == [b"%d" % e for e in range(30)]
    for episode in range(30, 60):  # still young, but capacity(10) = 40 bounds them
        spool.append(episode, b"%d" % episode)
    kept = spool.read(1, 0, 100)
    assert capacity(10) <= len(kept) < capacity(10) + 4 and kept[-1] == b"59"
    now[0] += 61  # a minute later the old files go, down to keep (whole files)
    spool.append(60, b"60")
    kept = spool.read(1, 0, 100)
    assert 10 <= len(kept) < 10 + 4 and kept[-1] == b"60"
    spool.close()
    with pytest.raises(ValueError, match="keep_s"):
        EpisodeSpool(str(tmp_path), start=2, keep=10, keep_s=-1)


def test_what_an_honest_spool_claims_always_passes_the_check(tmp_path):
    for total in (100, 143, 144, 300):  # up to capacity(keep) + SEGMENT - 1 kept at the worst
        directory = str(tmp_path / str(total))
        spool = EpisodeSpool(directory, start=1, keep=16)
        for episode in range(total):
            spool.append(episode, b"x")
        spool.close()
        claims = EpisodeSpool(directory, start=2, keep=16).predecessors
        assert spooled_claims({"spooled": claims}, 16) == [tuple(c) for c in claims] and claims[0][2] == total - 1


def test_spooled_claims_are_checked():
    assert spooled_claims({}, 10) == []
    most = capacity(10) + SEGMENT - 1
    assert spooled_claims({"spooled": [[5, 0, most]]}, 10) == [(5, 0, most)]
    for bad in ([[5, 0, most + 1]], [[5, 3, 2]], [[5, -1, 2]], [[5, 0]], [[5, True, 2]], "x",
                [[1, 0, 0]] * (MAX_PREDECESSORS + 1)):
        with pytest.raises(wire.WireError, match="spooled"):
            spooled_claims({"spooled": bad}, 10)


class _GridLog:
    """A 2-step grid-world episode log (the recorder checks it against a grid-5 run)."""

    def message_fields(self) -> dict:
        return dict(frames=np.zeros((3, 5, 5), np.uint8), goal=np.zeros((5, 5), np.uint8), frame_scale=1,
                    actions=np.array([1, 3], np.uint8), rewards=np.zeros(2, np.float32),
                    q=np.zeros((2, 4), np.float32), step_times=np.arange(3, dtype=np.int64))


def send_grid_episodes(sender: EpisodeSender, start: int, numbers) -> None:
    for n in numbers:
        sender.send(EpisodeResult(n, 0.0, 2, False, None, "", "t", 0.1, 0, start), _GridLog())


def spool_bed(tmp_path):
    """A hub's endpoint, a grid-5 run's configuration (its episode logs are small), and the
    run, spool and index paths: what a recorder and its sources share in these tests."""
    run_dir = str(tmp_path / "run")
    return (f"tcp/127.0.0.1:{free_port()}", TrainConfig(task="grid-5").resolve(), run_dir, str(tmp_path / "spool"),
            os.path.join(run_dir, "episodes", "index.jsonl"))


@pytest.mark.live
def test_episodes_of_a_source_that_died_while_the_recorder_was_down_are_recorded(tmp_path):
    """The double failure the cache alone loses (docs/RELIABILITY.md): the recorder goes, the
    source sends 10 more episodes and dies with its cache, then both come back. The successor
    names its predecessor's spool, the recorder asks it, and nothing is missing."""
    endpoint, config, run_dir, spool_dir, index = spool_bed(tmp_path)
    buses, recorder = [], None

    def bus():
        buses.append(open_bus("spool-test", connect=[endpoint], timeout=30))
        return buses[-1]

    def recorded() -> set:
        return {(e["source_start"], e["episode"]) for e in read_index(index)} if os.path.exists(index) else set()

    with running_hub(tmp_path, endpoint):
        try:
            recorder = Recorder(config, bus(), "spool-test", run_dir)
            first = EpisodeSender(bus(), "actor", "actor-0", config.episode_log_cache, spool_dir, start=1)
            time.sleep(1.0)  # the recorder's subscription known at the hub
            send_grid_episodes(first, 1, range(5))
            def written(want: set, also=lambda: None):
                def done() -> bool:
                    recorder._turn()
                    also()
                    return recorded() == want
                return done

            wait_for(written({(1, e) for e in range(5)}), 20, 0.05, "the first 5 episodes recorded")
            recorder.close()
            buses[0].close()  # the recorder is down ...
            send_grid_episodes(first, 1, range(5, 15))
            first.close()
            buses[1].close()  # ... and the source dies, its cache with it
            second = EpisodeSender(bus(), "actor", "actor-0", config.episode_log_cache, spool_dir, start=2)
            assert second.spool.predecessors == [[1, 0, 14]]
            recorder = Recorder(config, bus(), "spool-test", run_dir)
            time.sleep(1.0)
            send_grid_episodes(second, 2, range(3))
            want = {(1, e) for e in range(15)} | {(2, e) for e in range(3)}
            wait_for(written(want, second.answer), 40, 0.05, "the predecessor's episodes asked for and recorded")
            assert recorder.gaps.lost == 0 and recorder.bus.dropped.get("bad_episode_log", 0) == 0
        finally:
            if recorder is not None:
                recorder.close()
            for b in buses:
                b.close()


def test_a_live_sources_episodes_beyond_its_cache_come_back_from_its_spool(tmp_path):
    """The recorder is away while a source sends five times what its cache holds (4 here).
    Back, it finds the gap and asks the source's cache and its spool (which keeps its last
    minute): nothing is missing, nothing counted lost."""
    endpoint, config, run_dir, spool_dir, index = spool_bed(tmp_path)
    buses, recorder = [], None

    def bus():
        buses.append(open_bus("spool-test", connect=[endpoint], timeout=30))
        return buses[-1]

    def recorded(want: set, source: EpisodeSender):
        def done() -> bool:
            recorder._turn()
            source.answer()
            return os.path.exists(index) and {(e["source_start"], e["episode"]) for e in read_index(index)} == want
        return done

    with running_hub(tmp_path, endpoint):
        try:
            recorder = Recorder(config, bus(), "spool-test", run_dir)
            source = EpisodeSender(bus(), "actor", "actor-0", 4, spool_dir, start=1)
            time.sleep(1.0)  # the recorder's subscription known at the hub
            send_grid_episodes(source, 1, range(3))
            wait_for(recorded({(1, e) for e in range(3)}, source), 20, 0.05, "the first 3 episodes recorded")
            recorder.close()
            buses[0].close()  # the recorder is down while 20 more go out
            send_grid_episodes(source, 1, range(3, 23))
            recorder = Recorder(config, bus(), "spool-test", run_dir)
            time.sleep(1.0)
            send_grid_episodes(source, 1, range(23, 25))
            wait_for(recorded({(1, e) for e in range(25)}, source), 40, 0.05, "the episodes beyond the cache, from the spool")
            assert recorder.gaps.lost == 0 and recorder.gaps.asks >= 1
        finally:
            if recorder is not None:
                recorder.close()
            for b in buses:
                b.close()
