#!/bin/bash
# Generalisation on targets untouched by tuning: the frozen recipes, each final agent tested
# once on the held-out set and on random-N-novel (shapes no training set has; drawn after the
# recipes were frozen), with the tests fixed here before any of them ran. From the repository
# root: bash results/generalisation/run.sh   (then: python -m tools.generalisation results/generalisation)
#  2 blocks: make run ARGS="--task stacking:random-2 --egocentric true", seeds 0-2; the final
#            agent at the run's test epsilon 0.05, 200+ episodes of each set.
#  3 blocks: the mirror + remaining-goal recipe (docs/RESULTS.md, "What is left to build"),
#            seeds 0 and 1; each final agent at epsilon 0.05 and greedy with the loop breaker,
#            and the two as an ensemble (greedy, loop breaker).
# A run already finished (final_test.json) and a test already written are kept; a run stopped
# before its end (Ctrl-C) is continued from its checkpoints by the same command.
set -e
out=results/generalisation
py=.venv/bin/python
for s in 0 1 2; do
  d=$out/random-2-egocentric-s$s
  if [ ! -f $d/final_test.json ]; then
    $py -m launcher --task stacking:random-2 --egocentric true --seed $s --no-episode-logs --run-dir $d > $out/random-2-s$s.log 2>&1
  fi
  [ -f $d/novel.json ] || $py -m evaluator.evaluate $d/final.pt --targets random-2-heldout random-2-novel --episodes 200 --json $d/novel.json >> $out/random-2-s$s.log 2>&1
done
for s in 0 1; do
  d=$out/random-3-remaining-goal-s$s
  if [ ! -f $d/final_test.json ]; then
    $py -m launcher --task stacking:random-3 --egocentric true --samples-per-insert 16 --hidden 64,64 \
      --total-steps 1000000 --lr-final 5e-5 --mirror true --final-test-greedy true --remaining-goal true \
      --seed $s --no-episode-logs --run-dir $d > $out/random-3-s$s.log 2>&1
  fi
  [ -f $d/novel.json ] || $py -m evaluator.evaluate $d/final.pt --targets random-3-heldout random-3-novel --episodes 200 --epsilon 0.05 --json $d/novel.json >> $out/random-3-s$s.log 2>&1
  [ -f $d/novel-greedy-breaker.json ] || $py -m evaluator.evaluate $d/final.pt --targets random-3-heldout random-3-novel --episodes 200 --epsilon 0 --break-loops --json $d/novel-greedy-breaker.json >> $out/random-3-s$s.log 2>&1
done
e=$out/random-3-remaining-goal-ensemble-novel.json
[ -f $e ] || $py -m evaluator.evaluate $out/random-3-remaining-goal-s0/final.pt $out/random-3-remaining-goal-s1/final.pt --ensemble \
  --targets random-3-heldout random-3-novel --episodes 200 --epsilon 0 --break-loops --json $e > $out/random-3-ensemble.log 2>&1
echo all done
