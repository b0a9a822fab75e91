"""Which held-out targets are sideways translations of training targets.

    python -m tools.heldout_shapes [--sizes 2 3 4 5]

The held-out split (envs/targets.py, ``is_held_out``) is by occupancy grid, so no held-out
target is a training target; but one may be a training target moved sideways, which a policy
that sees the scene centred on the moving block (``--egocentric true``) meets as an input it
trained on. This prints, per size, how many of ``random-N-heldout`` are translations of
``random-N`` and of ``random-N`` with ``random-N-more``, and their names, and how many
targets ``random-N-novel`` (shapes no training set has; none is a translation) holds.
"""
from __future__ import annotations

import argparse

from envs.targets import get_target_set, target_set_names, translations_of


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", type=int, default=[2, 3, 4, 5])
    args = parser.parse_args(argv)
    known = target_set_names()
    print("| blocks | held-out targets | translations of random-N | of random-N or random-N-more | random-N-novel targets |\n"
          "|---|---|---|---|---|")
    names = {}
    for n in args.sizes:
        held, train = get_target_set(f"random-{n}-heldout"), get_target_set(f"random-{n}")
        more = get_target_set(f"random-{n}-more") if f"random-{n}-more" in known else ()
        of_train, of_either = translations_of(held, train), translations_of(held, train + more)
        names[n] = [t.name for t in of_train]
        novel = get_target_set(f"random-{n}-novel")
        assert not translations_of(novel, train + more), "random-N-novel holds only new shapes"
        print(f"| {n} | {len(held)} | {len(of_train)} | {len(of_either)} | {len(novel)} |", flush=True)
    for n, listed in names.items():
        print(f"random-{n}-heldout, translations of random-{n}: {', '.join(listed) or 'none'}")


if __name__ == "__main__":
    main()
