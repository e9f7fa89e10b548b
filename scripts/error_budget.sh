#!/usr/bin/env bash
# The error budget of docs/results.md (issue 16): `quadstate sim` on bound-60s and
# bound-60s-no-mocap, seeds 1–8, ideal and then each effect of
# `quadstate_scenario::effects` alone on top of it (`--effect NAME`). Writes every run's
# metrics to OUT (default target/error-budget), all of them to OUT/budget.json, and prints
# the markdown table from that file: per figure the median of its size over the seeds and
# the worst seed's value (signed: a drift's direction is the random tilt's).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/error-budget}
mkdir -p "$out"
# Only this run's files: the table globs them.
rm -f "$out"/*.json
exe=target/release/quadstate
# Always from the checkout's sources: a stale binary would give stale figures.
cargo build --release -q --bin quadstate
effects=(none imu-warm-up gyro-g-sensitivity imu-nonlinearity mocap-latency-jitter mocap-calibration-error
    leg-sensors contact-detection foot-slip uneven-ground)
for sc in bound-60s bound-60s-no-mocap; do
    for e in "${effects[@]}"; do
        flag=()
        [ "$e" = none ] || flag=(--effect "$e")
        for seed in 1 2 3 4 5 6 7 8; do
            "$exe" sim --scenario "$sc" --seed "$seed" "${flag[@]}" \
                --metrics "$out/$sc.$e.$seed.json" > /dev/null
        done
    done
done
python3 - "$out" "${effects[@]}" <<'PY'
import json, sys, glob, os, statistics
out, effects = sys.argv[1], sys.argv[2:]
runs = []
for f in sorted(glob.glob(os.path.join(out, "*.*.*.json"))):
    sc, e, seed = os.path.basename(f)[:-5].rsplit(".", 2)
    runs.append({"scenario": sc, "effect": e, "seed": int(seed), **json.load(open(f))})
json.dump(runs, open(os.path.join(out, "budget.json"), "w"), indent=1)
keys = [("pitch_rmse_deg", "pitch RMSE", "°", 4), ("height_rmse_mm", "CoM height RMSE", " mm", 3),
        ("height_drift_mm", "height drift", " mm", 2)]
counts = [("slip_events", "slips"), ("false_contacts", "false contacts"), ("missed_contacts", "missed contacts")]
for sc in ("bound-60s", "bound-60s-no-mocap"):
    print(f"\n{sc}, seeds 1–8 (median of the size / the worst seed):\n")
    print("| effect | " + " | ".join(k[1] for k in keys) + " | falls | "
          + " | ".join(c[1] + " (median)" for c in counts) + " |")
    print("|---|" + "---|" * (len(keys) + 1 + len(counts)))
    for e in effects:
        rs = [r for r in runs if r["scenario"] == sc and r["effect"] == e]
        cells = []
        for key, _, unit, digits in keys:
            v = [r[key] for r in rs]
            worst = max(v, key=abs)
            typical = statistics.median(abs(x) for x in v)
            cells.append(f"{typical:.{digits}f} / {worst:.{digits}f}{unit}")
        falls = sum(r["falls"] for r in rs)
        fell = [str(r["seed"]) for r in rs if r["falls"]]
        seeds = ("seed " if len(fell) == 1 else "seeds ") + ", ".join(fell)
        cells.append(f"{falls}" + (f" ({seeds})" if fell else ""))
        for key, _ in counts:
            cells.append(f"{statistics.median(r.get(key, 0) for r in rs):g}")
        name = "ideal" if e == "none" else f"`{e}`"
        print(f"| {name} | " + " | ".join(cells) + " |")
PY
