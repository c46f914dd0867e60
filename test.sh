#!/usr/bin/env bash
# The test suite: bash test.sh [pytest arguments]
set -euo pipefail
cd "$(dirname "$0")"
source scripts/venv.sh
python -m pytest "$@"
