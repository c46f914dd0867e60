#!/usr/bin/env bash
# The main job: plan the four default maneuvers, track them with each controller, compare
# the controllers under disturbances and model mismatch, write the report and figures.
#   bash run.sh [--out DIR] [other options of `deepleng run`]
set -euo pipefail
cd "$(dirname "$0")"
source scripts/venv.sh
deepleng run "$@"
