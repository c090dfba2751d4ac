#!/bin/sh
# Reproduces reports/drive_model.json: the trained `drive` preset served by ONE `bluevla serve`, driven by `bluevla
# sim` on held-out traffic (run seed 1000: reset seeds 1000000 + episode; training used seeds 0-59, its held-out
# shards 90-93), two scenarios at a time against the server (2 cores), then `bluevla analyze results`; the random
# `tiny` preset in direct mode as the floor; commentary accuracy (eval-text) and bench-model latencies.
# Run from the repository root with the venv's bin on PATH. Routes per scenario and mode: N_<mode>_<scenario>,
# else N_<mode>, else N (default 30); N_tiny routes per scenario for the random preset (default 5); BACKBONE: the
# trained backbone to serve (default the shipped `drive`; a directory to measure a candidate before shipping it).
OUT=${OUT:-/tmp/drive_eval}
PORT=${PORT:-8011}
N=${N:-30}
MODES=${MODES:-"direct language gate"}
SCENARIOS=${SCENARIOS:-"highway merge racetrack exit"}
VAL=${VAL:-runs/drive_val}
BACKBONE=${BACKBONE:-drive}
mkdir -p $OUT

drive() {  # drive <mode> <label> <routes> <scenario>...: at most two sims at once against $PORT
  mode=$1 label=$2 n=$3; shift 3
  PIDS=""
  for scenario in "$@"; do
    eval k=\${N_${mode}_${scenario}:-$n}
    [ "$k" -gt 0 ] || continue
    bluevla sim --url http://127.0.0.1:$PORT --scenario $scenario --mode $mode --episodes $k --seed 1000 \
      --out $OUT/$label/$scenario-$mode --no-progress > $OUT/$label-$scenario-$mode.log 2>&1 &
    PIDS="$PIDS $!"
    if [ $(echo $PIDS | wc -w) -ge 2 ]; then wait $PIDS; PIDS=""; fi
  done
  [ -z "$PIDS" ] || wait $PIDS  # a bare `wait` would wait for the server too
  for scenario in "$@"; do
    [ -f $OUT/$label/$scenario-$mode/results.json ] && bluevla analyze results \
      $OUT/$label/$scenario-$mode/results.json --json $OUT/$label/$scenario-$mode/analysis.json > /dev/null 2>&1
  done
}

serve() {  # serve <backbone>: start it on $PORT, set SERVER
  bluevla serve --backbone $1 --port $PORT --log-level warning > $OUT/serve-$(basename $1).log 2>&1 &
  SERVER=$!
}

serve $BACKBONE
trap 'kill $SERVER 2>/dev/null' EXIT
for mode in $MODES; do
  eval n=\${N_${mode}:-$N}
  drive $mode drive $n $SCENARIOS
done
kill $SERVER; wait $SERVER 2>/dev/null

if [ "${N_tiny:-5}" -gt 0 ]; then
  serve tiny
  drive direct tiny ${N_tiny:-5} $SCENARIOS
  kill $SERVER; wait $SERVER 2>/dev/null
fi

[ -d "$VAL" ] && bluevla train-backbone eval-text --backbone $BACKBONE --data $VAL --frames 200 --json $OUT/eval_text.json > /dev/null
bluevla bench-model --backbone $BACKBONE --frames 20 --warmup 3 --json $OUT/bench.json > /dev/null
