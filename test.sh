#!/usr/bin/env bash
# Run the whole vlmpose test suite. Sets everything up on first use (system libraries,
# Chromium for the browser tests, .venv). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh --test
exec .venv/bin/python -m pytest -q "$@"
