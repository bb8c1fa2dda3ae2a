#!/usr/bin/env bash
# Set up (tools/setup.sh) and run the main job on the built-in synthetic sequence (no download):
# render it on first use, track it with DVO on ground-truth depth, smooth, write and evaluate.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
.venv/bin/vo-run --dataset synthetic --seq 00 --out outputs/demo "$@"
