#!/usr/bin/env bash
# The targets of issue 16 on the scenarios of a robot that is not the filter's model
# (docs/results.md, "The realistic scenarios"): `quadstate sim` on bound-60s-real,
# bound-60s-real-no-mocap and bound-60s-slip, seeds 1–8. Writes every run's metrics to OUT
# (default target/realistic-STANCE-FEEDBACK), all of them to OUT/realistic.json, and prints the markdown
# tables from that file: each figure's median over the seeds and its worst seed, beside the
# target. STANCE (default foot_velocity) is the estimator's `estimator.filter.stance_model`,
# set over config/sim.toml (the ideal bound-60s and bound-60s-no-mocap are run too, for the
# comparison of the two stance models).
set -euo pipefail
cd "$(dirname "$0")/.."
stance=${STANCE:-foot_velocity}
# FEEDBACK=truth: the gait controller acts on the truth (`--controller-feedback truth`), so
# the falls left are the controller's own, not the estimate's.
feedback=${FEEDBACK:-estimate}
out=${1:-target/realistic-$stance-$feedback}
mkdir -p "$out"
rm -f "$out"/*.json
exe=target/release/quadstate
cargo build --release -q --bin quadstate
config="$out/config.toml"
sed "s/^stance_model = .*/stance_model = \"$stance\"/" config/sim.toml > "$config"
[ "$(grep -c "^stance_model = \"$stance\"" "$config")" = 1 ]
scenarios=(bound-60s-real bound-60s-real-no-mocap bound-60s-slip treadmill-60s pronk-60s bound-60s bound-60s-no-mocap)
for sc in "${scenarios[@]}"; do
    for seed in 1 2 3 4 5 6 7 8; do
        "$exe" sim --config "$config" --scenario "$sc" --seed "$seed" \
            --controller-feedback "$feedback" --metrics "$out/$sc.$seed.json" > /dev/null
    done
done
python3 - "$out" "${scenarios[@]}" <<'PY'
import json, sys, glob, os, statistics
out, scenarios = sys.argv[1], sys.argv[2:]
runs = []
for f in sorted(glob.glob(os.path.join(out, "*.*.json"))):
    sc, seed = os.path.basename(f)[:-5].rsplit(".", 1)
    runs.append({"scenario": sc, "seed": int(seed), **json.load(open(f))})
json.dump(runs, open(os.path.join(out, "realistic.json"), "w"), indent=1)
def get(r, key):
    v = r
    for k in key.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    return v
# (key, name, unit, digits, target for the scenario with / without motion capture)
rows = [("pitch_rmse_deg", "pitch RMSE", "°", 3, "≤ 0.1", "≤ 0.5"),
        ("height_rmse_mm", "CoM height RMSE", " mm", 2, "≤ 2", "—"),
        ("height_drift_mm", "height drift", " mm", 2, "—", "≤ 10 (size)"),
        ("falls", "falls", "", 0, "0", "0"),
        ("slip_events", "slip events", "", 0, "—", "—"),
        ("false_contacts", "false contacts", "", 0, "—", "—"),
        ("missed_contacts", "missed contacts", "", 0, "—", "—"),
        ("nees_in_band_fraction.attitude", "NEES in band: attitude", "", 3, "—", "—"),
        ("nees_in_band_fraction.position", "NEES in band: position", "", 3, "—", "—"),
        ("nees_in_band_fraction.velocity", "NEES in band: velocity", "", 3, "—", "—"),
        ("mean_nees.attitude", "mean NEES: attitude (3 if consistent)", "", 2, "≤ 6", "≤ 6"),
        ("mean_nees.position", "mean NEES: position", "", 2, "≤ 6", "≤ 6"),
        ("mean_nees.velocity", "mean NEES: velocity", "", 2, "≤ 6", "≤ 6"),
        ("planar.pitch_rmse_deg", "planar model: pitch RMSE", "°", 3, "—", "—"),
        ("planar.height_rmse_mm", "planar model: CoM height RMSE", " mm", 2, "—", "—")]
for sc in scenarios:
    rs = [r for r in runs if r["scenario"] == sc]
    mocap = "no-mocap" not in sc
    fb = os.environ.get('FEEDBACK', 'estimate')
    fb = "" if fb == "estimate" else f", the controller on the {fb}"
    print(f"\n{sc}, seeds 1–8 (stance model {os.environ.get('STANCE', 'foot_velocity')}{fb}):\n")
    print("| figure | median | worst seed | target |")
    print("|---|---|---|---|")
    for key, name, unit, digits, t_mocap, t_none in rows:
        v = [get(r, key) for r in rs if get(r, key) is not None]
        if not v:
            print(f"| {name} | — | — | |")
            continue
        size = lambda x: abs(x) if "drift" in key else x
        worst = max(v, key=lambda x: abs(x) if key.startswith(("pitch", "height", "falls", "slip", "false", "missed", "planar", "mean_nees")) else -x)
        seed = [r["seed"] for r in rs if get(r, key) == worst][0]
        med = statistics.median(size(x) for x in v)
        print(f"| {name} | {med:.{digits}f}{unit} | {worst:.{digits}f}{unit} (seed {seed}) | {t_mocap if mocap else t_none} |")
PY
