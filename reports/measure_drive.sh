#!/bin/sh
# Reproduces reports/drive_model.json: the trained `drive` preset served by ONE `bluevla serve`, driven by `bluevla
# sim` on held-out traffic (run seed 1000: reset seeds 1000000 + episode; training used seeds 0-17, its held-out
# shards 90-92), the three scenarios of a mode in parallel against the server, then `bluevla analyze results`.
# Run from the repository root with the venv's bin on PATH. Routes per scenario and mode: N_<mode>_<scenario>.
OUT=${OUT:-/tmp/drive_eval}
PORT=${PORT:-8011}
MODES=${MODES:-"direct language gate"}
mkdir -p $OUT
bluevla serve --backbone drive --port $PORT --log-level warning > $OUT/serve.log 2>&1 &
SERVER=$!
trap 'kill $SERVER' EXIT
for mode in $MODES; do
  PIDS=""
  for scenario in highway merge racetrack; do
    eval n=\${N_${mode}_${scenario}:-10}
    [ "$n" -gt 0 ] || continue
    bluevla sim --url http://127.0.0.1:$PORT --scenario $scenario --mode $mode --episodes $n --seed 1000 \
      --out $OUT/$scenario-$mode --manifest $OUT/$scenario-manifest.json --no-progress > $OUT/$scenario-$mode.log 2>&1 &
    PIDS="$PIDS $!"
  done
  wait $PIDS
  for scenario in highway merge racetrack; do
    [ -f $OUT/$scenario-$mode/results.json ] && bluevla analyze results $OUT/$scenario-$mode/results.json \
      --json $OUT/$scenario-$mode/analysis.json > /dev/null 2>&1
  done
done
