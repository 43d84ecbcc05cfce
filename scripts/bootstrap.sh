#!/usr/bin/env bash
# Create .venv and install the project into it. torch goes in first: the pinned CPU build
# (from this machine's local wheel index, or PyPI elsewhere). A machine whose system Python
# already has a CUDA torch keeps it: the venv then sees the system site-packages.
set -euo pipefail
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}

if [ ! -x "$VENV/bin/python" ]; then
  if "$PYTHON" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    echo "bootstrap: system torch has CUDA; the venv will use it"
    "$PYTHON" -m venv --system-site-packages "$VENV"
  else
    "$PYTHON" -m venv "$VENV"
  fi
fi
if ! "$VENV/bin/python" -W ignore -c 'import torch' 2>/dev/null; then
  echo "bootstrap: installing $TORCH_SPEC"
  "$VENV/bin/pip" install -q "$TORCH_SPEC" 2>&1 | grep -v "^WARNING: Location" || true
  "$VENV/bin/python" -W ignore -c 'import torch' # fail here, loudly, if torch did not install
fi
echo "bootstrap: installing poseconvgru[dev] (editable)"
"$VENV/bin/pip" install -q -e '.[dev]' 2>&1 | grep -v "^WARNING: Location" || true
"$VENV/bin/python" -c 'import core, ingest, trainer, ray, mcap, pyarrow, cv2' # fail loudly if incomplete
