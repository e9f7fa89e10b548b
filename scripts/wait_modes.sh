#!/usr/bin/env bash
# The estimator's wait modes side by side (docs/results.md, "Estimator wait modes"): each
# variant a 20 s `quadstate up` of config/sim.toml with estimator.wait and
# estimator.fifo_priority replaced and a namespace of its own, interleaved in two rounds.
# Summaries go to $OUT (default target/wait-modes). Needs SCHED_FIFO (root or LimitRTPRIO).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-target/wait-modes}
mkdir -p "$out"
cargo build --release -q
for r in 1 2; do
  for v in spin-normal spin-fifo80 phase-fifo80 event-fifo80; do
    wait=${v%%-*}; prio=0; [ "${v#*-}" = "fifo80" ] && prio=80
    sed -e "s/^wait = \"[a-z]*\"/wait = \"$wait\"/" -e "s/^fifo_priority = [0-9]*/fifo_priority = $prio/" \
        -e "s/^namespace = \"sim\"/namespace = \"m-$v-$r\"/" config/sim.toml > "$out/$v.toml"
    grep -q "^wait = \"$wait\"" "$out/$v.toml"
    target/release/quadstate up --config "$out/$v.toml" --duration 20 --summary "$out/$v-$r.json" > "$out/$v-$r.log" 2>&1
    echo "$v round $r: $out/$v-$r.json"
  done
done
