#!/usr/bin/env bash
# Identity check for changes that must not change behaviour: every offline figure the
# project reports — each scenario's metrics and full sample log at seed 7, the estimator
# replayed on each log with sim.toml's and robot.toml's estimator settings (with the planar
# model beside it), the fixed-lag smoother, and the BROAD scores 6D and 9D with their
# estimate series — written under $OUT (default target/identity/<commit>) with a SHA-256 of
# each file in $OUT/SHA256SUMS (wall-time figures and paths removed from the JSON first).
# Run it on both commits, each into its own $OUT, then `diff` the two SHA256SUMS files.
# It runs the offline tools only: the processes, their health and the benchmarks are not
# covered (the process tests and `quadstate bench` are).
# The BROAD part runs on the repository's excerpts in tests/data/broad, and on the full
# trials when ../shared/data/broad exists.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-target/identity/$(git rev-parse --short HEAD)$(git diff --quiet || echo -dirty)}
# A fresh directory: a file left from another run must not be hashed into this one.
[ -e "$out" ] && { echo "$out exists; remove it or set OUT" >&2; exit 1; }
mkdir -p "$out"
cargo build --release -q
q=target/release/quadstate
for s in rest-10min bound-60s bound-60s-no-mocap bound-60s-mocap-dropouts four-strides-fall; do
  $q sim --scenario "$s" --seed 7 --metrics "$out/$s.metrics.json" --out "$out/$s.log" > "$out/$s.stdout"
  $q estimate --input "$out/$s.log" --out "$out/$s.replay.csv" --metrics "$out/$s.replay.json" > /dev/null
  # The robot's estimator settings (interval-mean IMU samples, its gates and noise).
  $q estimate --input "$out/$s.log" --config config/robot.toml --out "$out/$s.robot-replay.csv" \
    --metrics "$out/$s.robot-replay.json" > /dev/null
done
$q estimate --input "$out/bound-60s.log" --smooth --metrics "$out/bound-60s.smooth.json" > /dev/null
trials=(tests/data/broad/*.csv.gz)
[ -d ../shared/data/broad ] && trials+=(../shared/data/broad/*.csv.gz)
for t in "${trials[@]}"; do
  n=$(basename "$(dirname "$t")")-$(basename "$t" .csv.gz)
  $q estimate --input "$t" --smooth --out "$out/$n.6d.csv" --metrics "$out/$n.6d.json" > /dev/null
  $q estimate --input "$t" --mag --out "$out/$n.9d.csv" --metrics "$out/$n.9d.json" > /dev/null
done
# Wall-time figures (throughput, seconds taken) and the input's path vary from run to run:
# they are removed from the JSON before hashing; everything else is hashed as written.
python3 - "$out" <<'PY'
import json, pathlib, sys
VARYING = {"steps_per_s", "samples_per_s", "samples_per_s_with_fixed_lag", "seconds", "input"}
def strip(v):
    if isinstance(v, dict):
        return {k: strip(x) for k, x in v.items() if k not in VARYING}
    if isinstance(v, list):
        return [strip(x) for x in v]
    return v
for f in sorted(pathlib.Path(sys.argv[1]).glob("*")):
    if f.suffix in (".json", ".stdout"):
        v = strip(json.loads(f.read_text()))
        f.with_name(f.name + ".id").write_text(json.dumps(v, sort_keys=True, indent=1))
PY
(cd "$out" && sha256sum -- *.id *.log *.csv > SHA256SUMS)
wc -l < "$out/SHA256SUMS"
