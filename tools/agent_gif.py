"""An animated GIF of a run's agent on each target of its task, from its episode logs.

    python -m tools.view RUN_DIR --gif [OUT.gif]     # default RUN_DIR/agent.gif

The frames are the ones the recorder stored (the evaluator's MCAP files): per target, the
episodes of the newest weights tested (the final test's, when the run got that far), a
successful one if there is one, the newest among them. One panel per target, the target's picture
beside the scene, the episode's end under it; shorter episodes hold their last frame.
"""
from __future__ import annotations

import glob
import os

import numpy as np
from PIL import Image, ImageDraw

from recorder.episode_files import read_episodes

PANEL = 192  # pixels a side each picture is drawn at (nearest pixel: cells stay sharp)
FRAME_MS = 120
HOLD_FRAMES = 8  # the finished structure stays on screen this many frames before the loop restarts


def pick_episodes(root: str) -> dict[str, dict]:
    """Per target, the episode to show (see the module's docstring)."""
    episodes = [e for path in sorted(glob.glob(os.path.join(root, "evaluator", "*.mcap"))) for e in read_episodes(path)]
    if not episodes:
        raise SystemExit(f"error: no evaluator episodes in {os.path.join(root, 'evaluator')} "
                         "(was the run started with --no-episode-logs, or stopped before its first test?)")
    chosen: dict[str, tuple] = {}
    for i, e in enumerate(episodes):  # newest weights first, then a success, then the newest episode
        key = (e["meta"]["weight_version"], bool(e["meta"]["success"]), i)
        target = e["meta"]["target"]
        if target not in chosen or key > chosen[target][0]:
            chosen[target] = (key, e)
    return {target: e for target, (_, e) in sorted(chosen.items())}


def _panel(goal: np.ndarray, frame: np.ndarray, caption: str) -> Image.Image:
    gap = 4
    h, w = frame.shape
    scale = max(1, PANEL // max(h, w))
    panel = Image.new("L", (2 * w * scale + gap, h * scale + 14), 40)
    panel.paste(Image.fromarray(goal).resize((w * scale, h * scale), Image.NEAREST), (0, 0))
    panel.paste(Image.fromarray(frame).resize((w * scale, h * scale), Image.NEAREST), (w * scale + gap, 0))
    ImageDraw.Draw(panel).text((2, h * scale + 1), caption, fill=230)
    return panel


def write_gif(run_dir: str, out: str | None = None) -> str:
    """Write the GIF; returns its path."""
    chosen = pick_episodes(os.path.join(run_dir, "episodes"))
    out = out or os.path.join(run_dir, "agent.gif")
    length = max(len(e["frames"]) for e in chosen.values()) + HOLD_FRAMES
    pictures = []
    for t in range(length):
        panels = []
        for target, e in chosen.items():
            frames = e["frames"]
            done = t >= len(frames) - 1
            caption = f"{target}: {e['meta']['reason'] if done else f'step {t}'}"
            panels.append(_panel(np.asarray(e["goal"], np.uint8), np.asarray(frames[min(t, len(frames) - 1)], np.uint8), caption))
        columns = min(len(panels), 3)
        rows = -(-len(panels) // columns)
        pw, ph = panels[0].size
        sheet = Image.new("L", (columns * (pw + 8), rows * (ph + 8)), 20)
        for i, panel in enumerate(panels):
            sheet.paste(panel, ((i % columns) * (pw + 8) + 4, (i // columns) * (ph + 8) + 4))
        pictures.append(sheet.convert("P"))
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    pictures[0].save(out, save_all=True, append_images=pictures[1:], duration=FRAME_MS, loop=0, optimize=True)
    return out
