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
echo "== 4. Tube-rack occupancy from the global view (geometric: plate RANSAC + grid fit + cap assignment)"
$CS tuberack occupancy "$SCAN/global" --out "$OUT/occupancy.json" --overlay "$OUT/occupancy.png"
echo
echo "== 5. Estimated occupancy next to the simulator's ground truth"
.venv/bin/python - "$SCAN/gt.json" "$OUT/occupancy.json" <<'PY'
import json, sys
gt, res = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))
occ, est = gt["occupancy"], res["occupancy"]
print(f"rack {gt['rack']}: {sum(map(sum, occ))} tubes of {len(gt['types_present'])} types: {', '.join(gt['types_present'])}")
print("          estimated              ground truth")
for r, (a, b) in enumerate(zip(est, occ)):
    print(f"  row {r}   {' '.join('#' if x else '.' for x in a)}    {' '.join('#' if x else '.' for x in b)}")
wrong = sum(x != y for a, b in zip(est, occ) for x, y in zip(a, b))
print(f"slots wrong: {wrong} of {len(occ) * len(occ[0])}; localisation + occupancy "
      f"{res['timing_ms']['localize'] + res['timing_ms']['occupancy']:.0f} ms")
PY
echo
echo "== 6. Zero-shot tube types: a rack of 2 types into a fresh library, then a rack that adds a third"
rm -f "$OUT/types.sqlite"
$CS -q sim tuberack --n 1 --seed 11 --tubes 12:12 --types 2:2 --type-names edta_lavender_13x75,urine_yellow_16x75 \
    --local-views --out "$OUT/types_a"
$CS -q sim tuberack --n 1 --seed 12 --tubes 14:14 --types 3:3 \
    --type-names edta_lavender_13x75,urine_yellow_16x75,citrate_blue_13x75 --local-views --out "$OUT/types_b"
$CS tuberack analyze "$OUT/types_a/scene_00000" --library "$OUT/types.sqlite" --out "$OUT/types_a.json"
$CS tuberack analyze "$OUT/types_b/scene_00000" --library "$OUT/types.sqlite" --out "$OUT/types_b.json"
$CS types list --library "$OUT/types.sqlite"
echo "(expected: the second rack brings back ids 1 and 2 and adds one new id for citrate_blue; if a known type ever"
echo " comes back as a new id, 'cellsight types merge A B' joins them)"
echo
echo "== 7. Disassembly: one simulated hard drive (lid off): gaps from the 45-degree RGB-D camera, parts from both cameras, screws from the top camera"
$CS -q sim hdd --n 1 --seed 5 --start 3 --stages lid_off --table flat --out "$OUT/hdd"
$CS disassembly analyze "$OUT/hdd/scene_00003" --out "$OUT/predicates.json"
.venv/bin/python - "$OUT/hdd/scene_00003/gt.json" "$OUT/predicates.json" <<'PY'
import json, sys
gt, doc = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))
print(f"drive {gt['brand']}, stage {gt['stage']}: ground truth {len(gt['gaps'])} gap(s) "
      f"{[g['volume_cm3'] for g in gt['gaps']]} cm3")
for g in doc["gaps"]:
    print(f"  found {g['volume_cm3']:8.2f} cm3 at world {g['center_world_m']} m, top-camera pixel {g.get('center_px_top')}")
print(f"screws: ground truth {len(gt['screws'])}, found {len(doc.get('screws', []))} in the {doc.get('screws_image')} image")
for s in doc.get("screws", [])[:4]:
    print(f"  screw at px {s['center_px']}, head {s.get('diameter_mm', float('nan')):.1f} mm, world {s.get('center_world_m')}")
PY
echo
echo "== 8. Depalletizing: empty a small simulated camshaft pallet (2 layers) and print the pick summary"
$CS depalletize run --sim --pallets 1 --seed 0 --layers 2 --top 4:6 --scale 0.5 --out "$OUT/depalletize"
echo
echo "Demo finished: look at $OUT/occupancy.png (fitted grid, green = occupied) and $SCAN/global/rgb.png;"
echo "'.venv/bin/cellsight --help' lists every command."
echo
echo "Next, the cell as a running system (HTTP API + operator page + robot socket, the simulated cell behind it):"
echo "  .venv/bin/cellsight serve --data $OUT/cell_data --robot-port 5001    # then open http://127.0.0.1:8750/"
