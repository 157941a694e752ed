#!/usr/bin/env bash
# Check the code without running it: ruff (lint rules in pyproject.toml [tool.ruff]) and mypy on all of
# vlmpose_core (the modules not yet passing are listed in [tool.mypy]). Sets up .venv like ./test.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
.venv/bin/ruff check --no-cache .
.venv/bin/mypy --no-incremental
