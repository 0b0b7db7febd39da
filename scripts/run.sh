#!/usr/bin/env bash
# Set everything up, then run the main job: TREND on Button-Press, eps = 0.4, 1 demo.
# Extra arguments go to `trend train`, e.g. scripts/run.sh --steps 5000
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
exec .venv/bin/trend train --config configs/quickstart.toml "$@"
