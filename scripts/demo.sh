#!/usr/bin/env bash
# `make demo`: render a simulated tube-rack scan, then inspect its global frame with `cellsight info`.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-demo_out}
CS=.venv/bin/cellsight
echo "== 1. Simulate one tube-rack scan (RealSense D405-like depth, ground truth in gt.json)"
$CS sim tuberack --n 1 --seed 7 --tubes 24:24 --types 3:3 --local-views --out "$OUT/sim"
SCAN="$OUT/sim/scene_00000"
echo
echo "== 2. Inspect the global view (frame folder v1: rgb.png, depth.png, camera.json)"
$CS info "$SCAN/global" --out "$OUT/info_global.json"
echo
echo "== 3. One local view from the in-hand camera"
LOCAL=$(ls -d "$SCAN"/local/* | head -n 1)
$CS info "$LOCAL"
echo
echo "== 4. Ground truth"
.venv/bin/python - "$SCAN/gt.json" <<'PY'
import json, sys
gt = json.load(open(sys.argv[1]))
occ = gt["occupancy"]
print(f"rack {gt['rack']}: {sum(map(sum, occ))} tubes of {len(gt['types_present'])} types: {', '.join(gt['types_present'])}")
for r, row in enumerate(occ):
    print("  row", r, " ".join("#" if x else "." for x in row))
print(f"views: {len(gt['views'])} (global + local)")
PY
echo
echo "Demo finished: open $SCAN/global/rgb.png, or run '.venv/bin/cellsight --help' for more."
