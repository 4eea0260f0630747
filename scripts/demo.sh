#!/usr/bin/env bash
# The main job: set up (if needed) and run the bundled simulation demo (`bridge demo`).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
exec bridge demo "$@"
