#!/usr/bin/env bash
# Screenshots of `quadstate assess` reports as a person sees them, in headless Chromium
# (Debian's `chromium` package): a BROAD trial as recorded, and the same with the IMU's
# z axis inverted (written as an IMU log and a motion-capture log).
#   scripts/assess_screenshots.sh [BROAD_TRIAL.csv.gz] [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
trial=${1:-../shared/data/broad/02_undisturbed_slow_rotation_B.csv.gz}
out=${2:-target/assess-screenshots}
mkdir -p "$out"
cargo build --release -q
bin=target/release/quadstate
shot() { # report dir, png, height
  chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --user-data-dir="$(mktemp -d)" --window-size=1300,"$3" --screenshot="$2" \
    "file://$(realpath "$1")/index.html" 2>/dev/null
}
$bin assess --input "$trial" --out "$out/as-recorded" > "$out/as-recorded.txt" 2>/dev/null
shot "$out/as-recorded" "$out/as-recorded.png" 2400
# The z axis inverted: the trial as logs, gyro and accelerometer z negated.
python3 - "$trial" "$out" <<'PY'
import csv, gzip, sys
trial, out = sys.argv[1], sys.argv[2]
rows = [r for r in csv.reader(l for l in gzip.open(trial, "rt") if not l.startswith("#"))]
h = {k: i for i, k in enumerate(rows[0])}
with open(f"{out}/imu.csv", "w") as imu, open(f"{out}/mocap.csv", "w") as moc:
    imu.write("t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n")
    moc.write("t_s,qw,qx,qy,qz,px,py,pz\n")
    for r in rows[1:]:
        g = lambda k: float(r[h[k]])
        imu.write(f"{r[h['t_s']]},{g('gyr_x')},{g('gyr_y')},{-g('gyr_z')},{g('acc_x')},{g('acc_y')},{-g('acc_z')}\n")
        moc.write(",".join(r[h[k]] for k in ["t_s", "ref_qw", "ref_qx", "ref_qy", "ref_qz", "ref_px", "ref_py", "ref_pz"]) + "\n")
PY
$bin assess --imu "$out/imu.csv" --mocap "$out/mocap.csv" --out "$out/z-inverted" > "$out/z-inverted.txt" 2>/dev/null
shot "$out/z-inverted" "$out/z-inverted.png" 1200
echo "screenshots: $out/as-recorded.png $out/z-inverted.png"
