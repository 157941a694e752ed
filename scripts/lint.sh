#!/usr/bin/env bash
# Check the code without running it: ruff (lint rules and layout, pyproject.toml [tool.ruff]) and mypy on all of
# vlmpose_core and the viewer (app/). Sets up .venv like ./test.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
.venv/bin/ruff check --no-cache .
.venv/bin/ruff format --check --no-cache .  # the layout is ruff's: run `ruff format .` before committing
.venv/bin/mypy --no-incremental
