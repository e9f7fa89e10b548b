#!/usr/bin/env bash
# Identity check for changes that must not change behaviour: every offline figure the
# project reports (each scenario's metrics and full sample log, the estimator replayed on a
# scenario log with and without the smoother, and the BROAD scores 6D and 9D with their
# estimate series) written under $OUT (default target/identity) with a SHA-256 of each file
# in $OUT/SHA256SUMS (wall-time figures and
# paths removed from the JSON first). Run it before and after, then `diff` the two SHA256SUMS files.
# The BROAD part runs when ../shared/data/broad exists (the full trials) and always on the
# repository's own excerpts in tests/data/broad.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-target/identity}
mkdir -p "$out"
cargo build --release -q
q=target/release/quadstate
for s in rest-10min bound-60s bound-60s-no-mocap bound-60s-mocap-dropouts four-strides-fall; do
  $q sim --scenario "$s" --seed 7 --metrics "$out/$s.metrics.json" --out "$out/$s.log" > "$out/$s.stdout"
  $q estimate --input "$out/$s.log" --out "$out/$s.replay.csv" --metrics "$out/$s.replay.json" > /dev/null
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
