#!/usr/bin/env bash
# Creates .venv and installs EchoTrack with the training, client and development extras.
# Idempotent: a second run only checks that everything is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# torch is pinned (see DEVELOPERS.md); pip takes the local CPU wheel where one is provided.
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[train,clients,dev]'
