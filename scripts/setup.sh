#!/usr/bin/env bash
# Create .venv and install the project with its test tools and both extras. Safe to run again.
# PyTorch is pinned and installed first: these machines keep its CPU build locally, while an
# unpinned torch would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements-torch.txt
# The extras: research (torch, for training) and smoother (gtsam, for the GTSAM smoothers); with
# --ray (scripts/test.sh passes it, so the Ray tests run) also ray, the --ray back end of
# docs/scale.md, which nothing else needs. The service alone installs without any of them:
# pip install . (docs/blueos.md).
EXTRAS="test,research,smoother"
if [ "${1:-}" = "--ray" ]; then
  EXTRAS="$EXTRAS,ray"
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[$EXTRAS]"
echo "setup done: .venv ready ($(.venv/bin/python --version))"
