#!/bin/sh
# Reproduces reports/sim_fairness.json: the privileged expert and the constant-speed lane keeper (each scenario's
# reference speed) on held-out traffic seeds (run seed 1000: reset seeds 1000000 + episode), 30 routes per scenario.
# Run from the repository root; OUT holds the per-run results.json / summary.json.
OUT=${OUT:-/tmp/sim_fairness}
EPISODES=${EPISODES:-30}
for scenario in highway intersection merge exit roundabout racetrack; do
  for policy in expert lane-keeper; do
    bluevla sim --policy $policy --scenario $scenario --episodes $EPISODES --seed 1000 \
      --out $OUT/$scenario-$policy --no-progress > $OUT/$scenario-$policy.log 2>&1
  done
done
