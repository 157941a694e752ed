#!/usr/bin/env bash
# Launch the vlmpose viewer on the bundled kitchen scene with the offline heuristic agent.
# Sets everything up on first use. Extra arguments go to vlmpose-viewer (e.g. --port 8081).
set -euo pipefail
cd "$(dirname "$0")"
bash scripts/setup.sh
exec .venv/bin/vlmpose-viewer --scene sample_scenes/kitchen.glb --model heuristic "$@"
