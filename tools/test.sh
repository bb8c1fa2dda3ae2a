#!/usr/bin/env bash
# Set up (tools/setup.sh) and run the whole test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
export ATEN_CPU_CAPABILITY=${ATEN_CPU_CAPABILITY:-avx2}
.venv/bin/python -m pytest "$@"
