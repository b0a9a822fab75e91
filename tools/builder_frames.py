"""Save frames of the scripted builder at work, as one PNG strip (and optionally a GIF).

    python -m tools.builder_frames --target-set paper-3 --target 3-arch --out docs/builder.png
"""
from __future__ import annotations

import argparse

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import envs  # noqa: E402
from envs.builder import builder_action  # noqa: E402

envs.register()  # the Gymnasium ids used below


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--target-set", default="paper-3")
    parser.add_argument("--target", default="3-arch")
    parser.add_argument("--frames", type=int, default=8, help="frames in the strip")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="docs/builder.png")
    parser.add_argument("--gif", default=None, help="also write every step as an animated GIF")
    args = parser.parse_args(argv)
    env = gym.make("TargetStacking-v0", target_set=args.target_set, render_mode="rgb_array", render_size=192).unwrapped
    obs, _ = env.reset(seed=args.seed, options={"target": args.target})
    frames = [(0, env.render(), obs["observation"])]
    step, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(builder_action(env))
        step += 1
        done = terminated or truncated
        frames.append((step, env.render(), obs["observation"]))
    picks = [frames[round(i * (len(frames) - 1) / (args.frames - 1))] for i in range(args.frames)]
    fig, axes = plt.subplots(2, args.frames, figsize=(1.9 * args.frames, 4.0))
    for col, (i, rgb, observation) in enumerate(picks):
        axes[0][col].imshow(rgb)
        axes[0][col].set_title(f"step {i}", fontsize=8)
        axes[1][col].imshow(observation, cmap="gray", vmin=0, vmax=255)
        for ax in axes[:, col]:
            ax.axis("off")
    axes[1][0].set_title("agent's 64x64 view", fontsize=8, loc="left")
    fig.suptitle(f"Scripted builder on {args.target} ({info['reason']}, OR {info['OR']:.2f})")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    if args.gif:
        from PIL import Image

        images = [Image.fromarray(rgb) for _, rgb, _ in frames]
        images[0].save(args.gif, save_all=True, append_images=images[1:], duration=120, loop=0)
        print(f"wrote {args.gif}")


if __name__ == "__main__":
    main()
