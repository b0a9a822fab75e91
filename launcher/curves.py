"""The run-level Rerun recording: training curves against environment steps.

One recording (id ``<run>-training``) saved to ``<run-dir>/training.rrd`` and, with
``--rerun-connect URL`` or ``--web``, streamed live to a Rerun viewer. Timeline ``env_steps``. Curves:
test-epoch SR (strict and the paper's), OR, the best SR so far and the held-out set's SR and OR
where the run has one, learner loss and mean Q, actors' epsilon, replay
size, weight version, training-episode success. A blueprint lays them out as a grid of plots.

Live only (``live_episodes``, the launcher's ``--web``): the newest test episode, logged into
the same recording by a second stream that goes to the viewer and not to the file (so
``training.rrd`` stays small): its goal and its frames at the ``env_steps`` the run had
reached when it arrived, step by step on a ``step`` timeline (scrub ``step`` to play it).

The same scalars, under the same names, also go to TensorBoard event files in
``<run-dir>/tensorboard`` (tensorboardX; ``tensorboard --logdir runs/`` compares runs), with
the environment steps as TensorBoard's step. tensorboardX imports torch, so it is imported
here, when a run's curves open (after the services have started), not with the launcher.
"""
from __future__ import annotations

import datetime
import math
import os

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

TENSORBOARD_DIR = "tensorboard"
PLOTS = (
    ("eval", "Test epochs: SR (strict, paper), OR, held-out"),
    ("train", "Training episodes: success (moving mean)"),
    ("learner/loss", "Learner loss"),
    ("learner/q_mean", "Mean Q"),
    ("actors/epsilon", "Epsilon"),
    ("replay/size", "Replay size"),
    ("learner/version", "Weight version"),
    ("rates", "Replay inserts/s and samples/s"),
)


TEST_EPISODE = "test_episode"  # where the live view shows the newest test episode


class TrainingCurves:
    def __init__(self, run_dir: str, run: str, connect_url: str | None = None, live_episodes: bool = False):
        from tensorboardX import SummaryWriter

        if live_episodes and not connect_url:
            raise ValueError("live_episodes needs a viewer to stream to (connect_url)")
        self.path = os.path.join(run_dir, "training.rrd")
        self.tensorboard = SummaryWriter(logdir=os.path.join(run_dir, TENSORBOARD_DIR), flush_secs=10)
        # An .rrd file sink keeps an index entry for every chunk it writes until the file is
        # closed (the file's footer), and a chunk is written per curve per batcher flush: at
        # Rerun's 0.2 s that was most of the launcher's memory growth (bench.launcher_memory;
        # docs/BENCHMARKS.md, the soak). So the file's batches are flushed every 10 s, as
        # TensorBoard's; every 2 s while a viewer watches live.
        flush = datetime.timedelta(seconds=2 if connect_url else 10)
        self.rec = rr.RecordingStream("target-stacking", recording_id=f"{run}-training",
                                      batcher_config=rr.ChunkBatcherConfig(flush_tick=flush))
        sinks = [rr.FileSink(self.path)]
        if connect_url:
            sinks.append(rr.GrpcSink(connect_url))
        self.rec.set_sinks(*sinks)
        # Each plot's x axis spans the whole run, not a window that follows the newest step (the
        # viewer's default while live, which left only the last ~1,000 steps of each curve).
        whole_run = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                          end=rrb.TimeRangeBoundary.infinite()))
        views = [rrb.TimeSeriesView(origin=o, name=n, axis_x=whole_run) for o, n in PLOTS]
        self.live = None
        if live_episodes:
            self.live = rr.RecordingStream("target-stacking", recording_id=f"{run}-training")
            self.live.set_sinks(rr.GrpcSink(connect_url))
            views += [rrb.Spatial2DView(origin=f"{TEST_EPISODE}/scene", name="Newest test episode"),
                      rrb.Vertical(rrb.Spatial2DView(origin=f"{TEST_EPISODE}/goal", name="Its goal"),
                                   rrb.TextDocumentView(origin=f"{TEST_EPISODE}/about", name="About it"))]
        self.rec.send_blueprint(rrb.Blueprint(rrb.Grid(*views)))
        self.steps = self._step = 0
        self._successes: list[float] = []  # the last 100 training episodes
        self._episodes = 0

    def _at(self, env_steps: int, exact: bool = False) -> None:
        """Log what follows at ``env_steps``: exactly there (a test epoch, at its boundary),
        or, for running stats that may arrive late, at the newest step seen so far."""
        self.steps = max(self.steps, int(env_steps))
        self._step = int(env_steps) if exact else self.steps
        self.rec.set_time("env_steps", sequence=self._step)

    def _scalar(self, path: str, value) -> None:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            self.rec.log(path, rr.Scalars(float(value)))
            self.tensorboard.add_scalar(path, float(value), global_step=self._step)

    def stats(self, role: str, source: str, fields: dict, env_steps: int) -> None:
        self._at(env_steps)
        if role == "learner":
            self._scalar("learner/loss", fields.get("loss"))
            self._scalar("learner/q_mean", fields.get("q_mean"))
            self._scalar("learner/version", fields.get("version"))
        elif role == "replay":
            self._scalar("replay/size", fields.get("size"))
            self._scalar("rates/inserts_per_s", fields.get("insert_rate"))
            self._scalar("rates/samples_per_s", fields.get("sample_rate"))
        elif role == "actor":
            self._scalar(f"actors/epsilon/{source}", fields.get("epsilon"))

    def evaluation(self, fields: dict) -> None:
        self._at(fields["env_steps"], exact=True)
        self._scalar("eval/SR", fields["SR"])
        self._scalar("eval/SR_paper", fields.get("SR_paper"))
        self._scalar("eval/OR", fields.get("OR"))
        self._scalar("eval/best_SR", fields.get("best_SR"))
        held = fields.get("heldout")
        if isinstance(held, dict):
            self._scalar("eval/heldout_SR", held.get("SR"))
            self._scalar("eval/heldout_SR_paper", held.get("SR_paper"))
            self._scalar("eval/heldout_OR", held.get("OR"))

    def episode(self, fields: dict) -> None:
        self._successes = self._successes[-99:] + [float(fields["success"])]
        self._episodes += 1
        if self._episodes % 20 == 0:
            step = fields.get("global_step")
            self._at(step if isinstance(step, int) and not isinstance(step, bool) else self.steps)
            self._scalar("train/success", sum(self._successes) / len(self._successes))

    def test_episode(self, message: dict) -> None:
        """An evaluator's ``episode_log`` (decoded and checked): into the live view only."""
        if self.live is None:
            return
        f = message["fields"]
        self.live.set_time("env_steps", sequence=self.steps)
        self.live.set_time("step", sequence=0)
        self.live.log(f"{TEST_EPISODE}/goal", rr.Image(message["goal"]))
        self.live.log(f"{TEST_EPISODE}/about", rr.TextDocument(
            f"epoch {f.get('epoch')}, target {f.get('target')}: {'success' if f.get('success') else 'failure'} "
            f"({f.get('reason', '')}), OR {f.get('OR')}, {len(message['actions'])} steps"))
        # The frames in one message (a column per timeline), not one log call each: an episode
        # of a few hundred steps is one send, at the cost of one.
        frames = np.asarray(message["frames"], dtype=np.uint8)
        n, height, width = frames.shape[:3]
        image_format = rr.components.ImageFormat(width=width, height=height, color_model="L", channel_datatype="U8")
        self.live.log(f"{TEST_EPISODE}/scene", rr.Image.from_fields(format=image_format), static=True)
        self.live.send_columns(f"{TEST_EPISODE}/scene",
                               indexes=[rr.TimeColumn("env_steps", sequence=np.full(n, self.steps, np.int64)),
                                        rr.TimeColumn("step", sequence=np.arange(n))],
                               columns=rr.Image.columns(buffer=frames.reshape(n, -1)))

    def close(self) -> None:
        self.tensorboard.close()
        for stream in (self.rec, self.live):
            if stream is None:
                continue
            try:
                stream.flush()
            except RuntimeError as error:  # a viewer that is gone; the file has what was logged
                print(f"note: the live view did not take the last curves: {error}", flush=True)
            stream.disconnect()
