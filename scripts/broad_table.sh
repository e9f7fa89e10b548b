#!/usr/bin/env bash
# The BROAD table of docs/results.md: `quadstate estimate` (causal, then --smooth, 6D and 9D)
# on every trial in DIR (default ../shared/data/broad), with VQF's figures from DIR/README.md,
# and the median throughput of the causal passes. Writes the metrics to OUT (default
# target/broad-table) and prints the markdown table.
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-../shared/data/broad}
out=${2:-target/broad-table}
mkdir -p "$out"
exe=target/release/quadstate
[ -x "$exe" ] || cargo build --release
for f in "$dir"/*.csv.gz; do
    t=$(basename "$f" .csv.gz)
    "$exe" estimate --smooth --input "$f" --metrics "$out/$t-6d.json" > /dev/null
    "$exe" estimate --smooth --mag --input "$f" --metrics "$out/$t-9d.json" > /dev/null
done
python3 - "$dir" "$out" <<'PY'
import json, re, sys, glob, os, statistics
dir, out = sys.argv[1], sys.argv[2]
vqf = {}
for line in open(os.path.join(dir, "README.md")):
    m = re.match(r"\|\s*(\d\d)\s*\|\s*([\d.]+)°\s*\|\s*([\d.]+)°\s*\|", line)
    if m:
        vqf[m.group(1)] = (float(m.group(2)), float(m.group(3)))
rows, sums, rates = [], [0.0] * 6, []
for f in sorted(glob.glob(os.path.join(out, "*-6d.json"))):
    t = os.path.basename(f)[:2]
    a = json.load(open(f))
    b = json.load(open(f.replace("-6d.json", "-9d.json")))
    v = vqf.get(t, (float("nan"), float("nan")))
    vals = [a["inclination_rmse_deg"], a["rts"]["inclination_rmse_deg"], v[0],
            b["total_rmse_deg"], b["rts"]["total_rmse_deg"], v[1]]
    sums = [s + x for s, x in zip(sums, vals)]
    rates += [a["samples_per_s"], b["samples_per_s"]]
    mark = lambda ours, ref: " ✗" if ours > ref else ""
    rows.append(f"| {t} | {vals[0]:.3f}°{mark(vals[0], v[0])} | {vals[1]:.3f}° | {v[0]:.2f}° "
                f"| {vals[3]:.3f}°{mark(vals[3], v[1])} | {vals[4]:.3f}° | {v[1]:.2f}° "
                f"| {b['inclination_rmse_deg']:.3f}° / {b['heading_rmse_deg']:.3f}° |")
n = len(rows)
print("| trial | 6D inclination, causal | 6D, `--smooth` (offline) | VQF 6D | 9D total, causal "
      "| 9D, `--smooth` (offline) | VQF 9D | 9D inclination / heading |")
print("|---|---|---|---|---|---|---|---|")
print("\n".join(rows))
m = [s / n for s in sums]
print(f"| mean | **{m[0]:.3f}°** | {m[1]:.3f}° | {m[2]:.3f}° | **{m[3]:.3f}°** | {m[4]:.3f}° "
      f"| {m[5]:.3f}° | |")
print(f"\n✗: worse than VQF. Throughput of the causal passes (`samples_per_s`, {len(rates)} "
      f"runs): median {statistics.median(rates) / 1e6:.2f} M samples/s, "
      f"{min(rates) / 1e6:.2f}–{max(rates) / 1e6:.2f}.")
PY
