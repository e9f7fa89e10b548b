#!/usr/bin/env bash
# Estimator variants side by side on the simulated robot (docs/results.md, "The
# motion-capture frame's tilt, and the stance legs' noise"): for each seed, each case (a
# scenario and its effects) is run with each variant (edits of config/sim.toml) in turn, so
# the variants are interleaved; every run's metrics go to OUT (default target/variants-STUDY),
# all of them to OUT/variants.json, and the markdown table is printed from that file (the
# median over the seeds / the worst seed, and the falls summed).
#
# STUDY (the first argument) is one of
#   tilt       the motion-capture frame's tilt fit off and on (the defaults), seeds 1–8;
#   tilt-grid  the fit's patch size and patch scatter, seeds 101–108 (how the defaults
#              were chosen);
#   legs       the stance legs' velocity noise, 0.05 and 0.4 m/s, with robot.toml's
#              motion-capture noise, seeds 1–8;
#   legs-grid  that noise from 0.05 to 0.8 m/s, seeds 101–108;
#   rest       the zero-velocity update of a body still on no leg off and on (0.02 m/s),
#              seeds 1–8.
# SEEDS overrides the seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
study=${1:?usage: scripts/variants_table.sh tilt|tilt-grid|legs|legs-grid|rest [OUT]}
out=${2:-target/variants-$study}
exe=target/release/quadstate
cargo build --release -q --bin quadstate

tilt_on='s/^mocap_tilt_prior_sigma_rad = .*/mocap_tilt_prior_sigma_rad = 0.002/'
robot_mocap='s/^mocap_pos_extra_sigma_m = .*/mocap_pos_extra_sigma_m = 0.0005/;s/^mocap_att_extra_sigma_rad = .*/mocap_att_extra_sigma_rad = 0.002/'
legs() { echo "$robot_mocap;s/^leg_vel_sigma_mps = .*/leg_vel_sigma_mps = $1/"; }
declare -A variant
case "$study" in
    tilt)
        seeds=${SEEDS:-1 2 3 4 5 6 7 8}
        names=(off on)
        variant[off]=''
        variant[on]=$tilt_on
        cases=("bound-60s" "bound-60s mocap-calibration-error" "bound-60s uneven-ground"
            "bound-60s mocap-calibration-error uneven-ground" "bound-60s-real"
            "bound-60s-slip" "treadmill-60s")
        ;;
    tilt-grid)
        seeds=${SEEDS:-101 102 103 104 105 106 107 108}
        names=()
        for patch in 0.5 1.0; do
            for sigma in 0.01 0.02; do
                n="patch-$patch-sigma-$sigma"
                names+=("$n")
                variant[$n]="$tilt_on;s/^foothold_patch_m = .*/foothold_patch_m = $patch/;s/^foothold_sigma_m = .*/foothold_sigma_m = $sigma/"
            done
        done
        names+=(off)
        variant[off]=''
        cases=("bound-60s mocap-calibration-error" "bound-60s uneven-ground")
        ;;
    legs)
        seeds=${SEEDS:-1 2 3 4 5 6 7 8}
        names=(leg-0.05 leg-0.4)
        variant[leg-0.05]=$(legs 0.05)
        variant[leg-0.4]=$(legs 0.4)
        cases=("bound-60s leg-sensors contact-detection" "bound-60s-real" "bound-60s")
        ;;
    legs-grid)
        seeds=${SEEDS:-101 102 103 104 105 106 107 108}
        names=()
        for s in 0.05 0.1 0.2 0.4 0.8; do
            names+=("leg-$s")
            variant[leg-$s]=$(legs "$s")
        done
        cases=("bound-60s leg-sensors contact-detection" "bound-60s-real")
        ;;
    rest)
        seeds=${SEEDS:-1 2 3 4 5 6 7 8}
        names=(off on)
        variant[off]='s/^rest_velocity_sigma_mps = .*/rest_velocity_sigma_mps = 0.0/'
        variant[on]=''
        cases=("bound-60s-real-no-mocap" "bound-60s-no-mocap leg-sensors" "bound-60s-real"
            "bound-60s" "four-strides-fall")
        ;;
    *)
        echo "unknown study $study" >&2
        exit 2
        ;;
esac

mkdir -p "$out"
rm -f "$out"/*.json
for n in "${names[@]}"; do
    sed -e "${variant[$n]}" config/sim.toml > "$out/$n.toml"
    # Each edit must have taken: a renamed key would otherwise run the defaults silently.
    if [ -n "${variant[$n]}" ] && cmp -s config/sim.toml "$out/$n.toml"; then
        echo "variant $n changed nothing" >&2
        exit 1
    fi
done
for seed in $seeds; do
    for c in "${!cases[@]}"; do
        read -r scenario effects <<< "${cases[$c]}"
        flags=()
        for e in $effects; do flags+=(--effect "$e"); done
        for n in "${names[@]}"; do
            "$exe" sim --config "$out/$n.toml" --scenario "$scenario" "${flags[@]}" \
                --seed "$seed" --metrics "$out/$n.$c.$seed.json" > /dev/null
        done
    done
done
python3 - "$out" "$study" "${cases[@]}" <<'PY'
import json, sys, glob, os, statistics
out, study, cases = sys.argv[1], sys.argv[2], sys.argv[3:]
runs = []
for f in sorted(glob.glob(os.path.join(out, "*.*.*.json"))):
    name, case, seed = os.path.basename(f)[:-5].rsplit(".", 2)
    runs.append({"variant": name, "case": cases[int(case)], "seed": int(seed), **json.load(open(f))})
json.dump(runs, open(os.path.join(out, "variants.json"), "w"), indent=1)
seeds = sorted({r["seed"] for r in runs})
print(f"\n{study}, seeds {seeds[0]}–{seeds[-1]} (median / largest over the seeds; falls summed):\n")
print("| case | variant | CoM height RMSE | pitch RMSE | position RMSE | falls | fitted tilt | patches |")
print("|---|---|---|---|---|---|---|---|")
variants = list(dict.fromkeys(r["variant"] for r in runs))
for case in cases:
    for v in variants:
        rs = [r for r in runs if r["case"] == case and r["variant"] == v]
        if not rs:
            continue
        def mw(f, digits):
            x = [f(r) for r in rs]
            return f"{statistics.median(x):.{digits}f} / {max(x):.{digits}f}"
        print(f"| `{case}` | {v} | {mw(lambda r: r['height_rmse_mm'], 2)} mm"
              f" | {mw(lambda r: r['pitch_rmse_deg'], 4)}° | {mw(lambda r: r['pos_rmse_mm'], 2)} mm"
              f" | {sum(r['falls'] for r in rs)} | {mw(lambda r: r['mocap_tilt']['fitted_deg'], 4)}°"
              f" | {mw(lambda r: r['mocap_tilt']['patches'], 0)} |")
PY
