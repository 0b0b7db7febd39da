#!/usr/bin/env bash
# Set everything up, then run the main job on the embedded default: `trend up` starts the learner,
# the scripted labeller (eps = 0.4), two explore actors and an eval actor as local processes over
# Zenoh on loopback — TREND on Button-Press with 1 demo. Extra arguments go to `trend up`,
# e.g. scripts/run.sh --actors 4 --steps 5000
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
exec .venv/bin/trend up --config configs/quickstart.toml "$@"
