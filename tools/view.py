"""List a run's episodes and open one in the Rerun viewer.

    python -m tools.view RUN_DIR                       # the last episodes, with results
    python -m tools.view RUN_DIR --episode 12 [--source actor-0]   # open it in the viewer
    python -m tools.view RUN_DIR --episode 12 --save ep12.rrd      # headless: write an .rrd
    python -m tools.view RUN_DIR --episode 12 --frames ep12.png    # a strip of its frames
    python -m tools.view RUN_DIR --gif [OUT.gif]   # the agent on each target (tools/agent_gif.py)

Episodes are read from the MCAP files (which every episode reaches), so an episode can be
saved or shown even when the recorder skipped its .rrd (``--rrd-every``).
"""
from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys

import numpy as np

from envs.spec import GRID_WORLD_ACTIONS, STACKING_ACTIONS
from recorder.episode_files import APP_ID, read_episodes, read_index, rerun_blueprint, write_rrd

ACTIONS = {len(names): names for names in (STACKING_ACTIONS, GRID_WORLD_ACTIONS)}  # by the number of Q-values


MCAP_MAGIC = b"\x89MCAP0\r\n"  # how an MCAP file starts and how a finished one ends


def find_episode(root: str, source: str, episode: int) -> dict:
    unfinished = []
    for path in sorted(glob.glob(os.path.join(root, source, "*.mcap"))):
        episodes = read_episodes(path)  # a file cut short reads up to the cut
        for found in episodes:
            if found["meta"].get("episode") == episode:
                return found
        if not _finished(path):
            unfinished.append(f"{path} ends early (cut short, damaged, or still being written) and holds "
                              f"{len(episodes)} whole episode{'s' * (len(episodes) != 1)}"
                              + (f", {episodes[0]['meta'].get('episode')} to {episodes[-1]['meta'].get('episode')}"
                                 if episodes else ""))
    raise SystemExit(f"error: episode {episode} of {source!r} is not in {os.path.join(root, source)}"
                     + "".join(f"\n  {line}" for line in unfinished))


def _finished(path: str) -> bool:
    """Whether an MCAP file ends as a closed writer leaves it."""
    try:
        with open(path, "rb") as f:
            f.seek(max(0, os.path.getsize(path) - len(MCAP_MAGIC)))
            return f.read() == MCAP_MAGIC and os.path.getsize(path) > 2 * len(MCAP_MAGIC)
    except OSError:
        return False


def episode_arrays(found: dict):
    steps = found["steps"]
    n_actions = len(steps[0]["q"]) if steps else 3
    names = ACTIONS.get(n_actions, tuple(str(i) for i in range(n_actions)))
    return (np.stack(found["frames"]), found["goal"], np.array([s["action"] for s in steps], np.uint8),
            np.array([s["reward"] for s in steps], np.float32),
            np.array([s["q"] for s in steps], np.float32).reshape(len(steps), n_actions), names)


def save_frames(found: dict, path: str, columns: int = 10) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames, goal, actions, rewards, _, names = episode_arrays(found)
    picks = np.unique(np.linspace(0, len(frames) - 1, min(columns, len(frames))).round().astype(int))
    fig, axes = plt.subplots(1, len(picks) + 1, figsize=(1.6 * (len(picks) + 1), 2.2))
    axes[0].imshow(goal, cmap="gray", vmin=0, vmax=255)
    axes[0].set_title("target", fontsize=8)
    for ax, t in zip(axes[1:], picks):
        ax.imshow(frames[t], cmap="gray", vmin=0, vmax=255)
        label = f"step {t}" + (f"\n{names[actions[t - 1]]} {rewards[t - 1]:+.0f}" if t else "\nstart")
        ax.set_title(label, fontsize=7)
    for ax in axes:
        ax.axis("off")
    m = found["meta"]
    fig.suptitle(f"{m['source']} episode {m['episode']}: {m['target']}, {m['reason']}, OR {m['OR']}, "
                 f"weights v{m['weight_version']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="a run directory (runs/...)")
    parser.add_argument("--episode", type=int, default=None, help="episode number to open")
    parser.add_argument("--source", default="evaluator", help="actor-N or evaluator (default evaluator)")
    parser.add_argument("--save", default=None, help="write the episode as an .rrd here instead of opening a viewer")
    parser.add_argument("--frames", default=None, help="write a PNG strip of the episode's frames here")
    parser.add_argument("--last", type=int, default=20, help="how many episodes to list")
    parser.add_argument("--gif", nargs="?", const="", default=None, metavar="OUT",
                        help="write an animated GIF of the agent on each target (default RUN_DIR/agent.gif)")
    args = parser.parse_args(argv)
    if args.gif is not None:
        from tools.agent_gif import write_gif

        print(f"wrote {write_gif(args.run_dir, args.gif or None)}")
        return 0
    root = os.path.join(args.run_dir, "episodes")
    if not os.path.isdir(root):
        raise SystemExit(f"error: {root} does not exist (was the run started with --no-episode-logs?)")
    if args.episode is None:
        columns = ("source", "episode", "target", "reason", "OR", "length", "weight_version")
        entries = [e for e in read_index(os.path.join(root, "index.jsonl"))  # lines of another shape: damaged, skipped
                   if isinstance(e, dict) and all(k in e for k in columns) and args.source in ("all", e["source"])]
        print(f"{len(entries)} episodes from {args.source} (--source actor-0 / evaluator / all); the last {args.last}:")
        print(f"{'source':<12}{'episode':>8}  {'target':<12}{'reason':<11}{'OR':>6} {'length':>6} {'weights':>8}")
        for e in entries[-args.last:]:
            orr = f"{e['OR']:.2f}" if isinstance(e["OR"], (int, float)) else ""
            print(f"{e['source']:<12}{e['episode']:>8}  {e['target']:<12}{e['reason']:<11}{orr:>6} {e['length']:>6} {'v' + str(e['weight_version']):>8}")
        print("open one: python -m tools.view RUN_DIR --source SOURCE --episode N [--save out.rrd]")
        return 0
    found = find_episode(root, args.source, args.episode)
    if args.frames:
        save_frames(found, args.frames)
        print(f"wrote {args.frames}")
    if args.frames and not args.save:
        return 0
    target = args.save or os.path.join(root, args.source, "rrd", f"view-ep{args.episode:06d}.rrd")
    frames, goal, actions, rewards, q, names = episode_arrays(found)
    run = found["meta"]["run"]
    write_rrd(target, f"{run}-{args.source}-ep{args.episode}", found["meta"], frames, goal, actions, rewards, q, names)
    blueprint = os.path.join(root, "episode.rbl")
    if not os.path.exists(blueprint):
        rerun_blueprint(names).save(APP_ID, blueprint)
    if args.save:
        print(f"wrote {target} (layout: {blueprint}; open both: rerun {target} {blueprint})")
        return 0
    viewer = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        print(f"no display here: wrote {target}; open it where there is one:\n  rerun {target} {blueprint}\n"
              f"or in a browser: rerun --web-viewer {target} {blueprint}")
        return 0
    return subprocess.call([viewer, target, blueprint])


if __name__ == "__main__":
    sys.exit(main())
