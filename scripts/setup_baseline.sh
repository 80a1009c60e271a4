#!/usr/bin/env bash
# Builds the optional YOLO11n-seg baseline environment in .venv-baseline/ (idempotent; issue 10 item 5).
# Usage: scripts/setup_baseline.sh   (or: make baseline-env)
#
# Kept apart from .venv on purpose: ultralytics needs torch 2.14.1 + torchvision 0.29.1 (the CUDA build with its
# nvidia-* wheels, ~6 GB on disk) and installs the non-headless opencv-python, which clashes with the
# opencv-python-headless that .venv uses. cellsight itself is NOT installed here: the worker script
# (src/cellsight/bench/_yolo_worker.py) is standalone and needs only ultralytics + pycocotools; the main venv runs
# it as a subprocess (cellsight.bench.yolo_baseline).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-baseline
TORCH_PIN="torch==2.14.1"
TORCHVISION_PIN="torchvision==0.29.1"
ULTRALYTICS_PIN="ultralytics==8.4.190"
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
      PY=$cand; break
    fi
  done
fi
if [ -z "$PY" ]; then echo "setup_baseline: Python >= 3.11 is required (none found on PATH)" >&2; exit 1; fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup_baseline: creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
echo "setup_baseline: installing $TORCH_PIN $TORCHVISION_PIN $ULTRALYTICS_PIN pycocotools (several GB; takes a while)"
"$VENV/bin/python" -m pip install -q "$TORCH_PIN" "$TORCHVISION_PIN"
"$VENV/bin/python" -m pip install -q "$ULTRALYTICS_PIN" pycocotools
# ultralytics checks its requirements at run time and may try to pip-install missing ones; the worker disables
# that too (YOLO_AUTOINSTALL=false), this is the import check.
YOLO_OFFLINE=1 "$VENV/bin/python" -c "import torch, torchvision, ultralytics, pycocotools, cv2; print('torch', torch.__version__, 'torchvision', torchvision.__version__, 'ultralytics', ultralytics.__version__)" \
  || { echo "setup_baseline: import check failed" >&2; exit 1; }
echo "setup_baseline: baseline environment ready in $VENV ($(du -sh "$VENV" | cut -f1))"
