#!/usr/bin/env bash
# Builds the project environment in .venv/ (idempotent). Usage: scripts/setup.sh [--train|--test]
#   (none)   the core + dev tools + the service extra (`cellsight serve`): enough for `make demo`
#   --train  also PyTorch (CPU wheel torch==2.13.0 when it is available locally) and ONNX, for training/export
#   --test   --train plus the `depth` extra (transformers), so the tests cover export parity and model loaders,
#            the service / viz / dist / ros extras, and Debian's chromium + chromium-driver for the operator-page test
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for cand in python3.11 python3.12 python3.13 python3; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
      PY=$cand; break
    fi
  done
fi
if [ -z "$PY" ]; then echo "setup: Python >= 3.11 is required (none found on PATH)" >&2; exit 1; fi

# Open3D's Linux wheels link against libusb-1.0 (Debian package libusb-1.0-0).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing the system library libusb-1.0-0 (needed by open3d)"
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "setup: open3d needs the system library libusb-1.0: run 'sudo apt-get install libusb-1.0-0' (Debian/Ubuntu) and retry" >&2
    exit 1
  fi
fi

# The operator-page test drives the system browser (never a downloaded one).
if [ "${1:-}" = "--test" ] && ! { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; }; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing chromium + chromium-driver (browser test of the operator page)"
    apt-get install -y -q chromium chromium-driver >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium chromium-driver >/dev/null; } || echo "setup: chromium not installed; the browser test will be skipped" >&2
  else
    echo "setup: no chromium/chromedriver (sudo apt-get install chromium chromium-driver); the browser test will be skipped" >&2
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if [ "${1:-}" = "--train" ] || [ "${1:-}" = "--test" ]; then
  # The CPU build lies on this machine's disk; a plain 'torch' would pull a multi-GB CUDA build.
  "$VENV/bin/python" -m pip install -q "torch==2.13.0" || "$VENV/bin/python" -m pip install -q "torch>=2.4"
  extras="dev,train,service"
  [ "${1:-}" = "--test" ] && extras="dev,train,depth,service,viz,dist,ros"
  "$VENV/bin/python" -m pip install -q -e ".[$extras]"
else
  "$VENV/bin/python" -m pip install -q -e ".[dev,service]"
fi
"$VENV/bin/python" -c "import open3d, cv2, onnxruntime, cellsight" || { echo "setup: import check failed" >&2; exit 1; }
echo "setup: environment ready in $VENV ($("$VENV/bin/python" --version))"
