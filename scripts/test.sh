#!/usr/bin/env bash
# Set everything up, then run the linter and the whole test suite.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
.venv/bin/ruff check .
exec .venv/bin/python -m pytest "$@"
