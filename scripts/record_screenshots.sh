#!/usr/bin/env bash
# Screenshots of issue 18's views as a person sees them: `quadstate top` in a tmux terminal
# (its screen captured with colours, drawn by headless Chromium), and the estimate report of a
# live recording opened in headless Chromium (Debian's `chromium` package; tmux).
#   scripts/record_screenshots.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/record-screenshots}
mkdir -p "$out"
cargo build --release -q
bin=$PWD/target/release/quadstate
ns="shots-$$"
cfg="$out/sim.toml"
sed "s/^namespace = \"sim\"/namespace = \"$ns\"/" config/sim.toml > "$cfg"
rm -rf "$out/recording"
"$bin" up --config "$cfg" --duration 20 --record "$out/recording" > "$out/up.txt" 2>&1 &
up=$!
sleep 6
session="qs-shot-$$"
tmux new-session -d -s "$session" -x 150 -y 34 "$bin top --config $cfg"
sleep 3
tmux capture-pane -p -t "$session" > "$out/top.txt"
tmux kill-session -t "$session"
wait "$up"
python3 - "$out/top.txt" "$out/top.html" <<'PY'
import html, sys
text = open(sys.argv[1]).read().rstrip("\n")
open(sys.argv[2], "w").write(
    "<!doctype html><meta charset=utf-8><body style='margin:0;background:#111'>"
    "<pre style='margin:0;padding:12px;color:#ddd;font:14px DejaVu Sans Mono,monospace'>"
    + html.escape(text) + "</pre>")
PY
shot() { # page, png, width, height
  chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --user-data-dir="$(mktemp -d)" --window-size="$3","$4" --screenshot="$2" \
    "file://$(realpath "$1")" 2>/dev/null
}
shot "$out/top.html" "$out/top.png" 1300 560
"$bin" estimate --input "$out/recording" --report "$out/report" > "$out/report.json" 2>/dev/null
shot "$out/report/index.html" "$out/report.png" 1300 2600
echo "screenshots: $out/top.png $out/report.png (the recording: $out/recording)"
