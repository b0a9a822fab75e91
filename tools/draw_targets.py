"""Draw every target of the paper's sets (and a few random ones) as a PNG contact sheet.

    python -m tools.draw_targets --out docs/targets.png
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import envs  # noqa: E402
from envs.builder import build  # noqa: E402

envs.register()  # the Gymnasium ids used below


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="docs/targets.png")
    parser.add_argument("--sets", default="paper-2,paper-3,paper-4,random-4,random-4-heldout")
    parser.add_argument("--columns", type=int, default=5)
    args = parser.parse_args(argv)
    sets = args.sets.split(",")
    fig, axes = plt.subplots(len(sets), args.columns, figsize=(2.2 * args.columns, 2.4 * len(sets)), squeeze=False)
    for row, name in enumerate(sets):
        env = gym.make("TargetStacking-v0", target_set=name, render_mode="rgb_array", render_size=160).unwrapped
        for col in range(args.columns):
            ax = axes[row][col]
            ax.set_xticks([])
            ax.set_yticks([])
            if col >= len(env.targets):
                ax.axis("off")
                continue
            info, _, _ = build(env, seed=col, target=col)
            ax.imshow(env.render())
            order = " ".join("S" if o == "standing" else "L" for o in env.target.orientations)
            ax.set_title(f"{env.target.name}\n{order} ({info['reason']})", fontsize=8)
        axes[row][0].text(-0.15, 0.5, name, transform=axes[row][0].transAxes, rotation=90, va="center", ha="right", fontsize=10)
        env.close()
    fig.suptitle("Target sets (L = lying, S = standing, in build order); built by the scripted builder")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
