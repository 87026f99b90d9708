#!/usr/bin/env bash
# One command for the demo on a fresh machine: set up .venv (scripts/setup-venv.sh), then start the
# REST service and the viser scene in one process (python -m server --scene) with the shipped model.
# Environment: RDMP_PORT (API, default 8000), RDMP_SCENE_PORT (scene, default 8080), RDMP_HOST,
# RDMP_DATA_DIR, RDMP_SCENE_VIEWER=meshcat for the meshcat view instead of viser.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-venv.sh
export RDMP_PORT="${RDMP_PORT:-8000}"
export RDMP_SCENE_PORT="${RDMP_SCENE_PORT:-8080}"
HOST="${RDMP_HOST:-127.0.0.1}"
if [ ! -f "${RDMP_DEFAULT_MODEL_PATH:-models/default.json}" ]; then
  echo "[demo] note: ${RDMP_DEFAULT_MODEL_PATH:-models/default.json} not found; the service starts without a model" >&2
fi
echo "[demo] API:   http://${HOST}:${RDMP_PORT}/api/v1   docs: http://${HOST}:${RDMP_PORT}/docs   health: http://${HOST}:${RDMP_PORT}/healthz"
echo "[demo] scene: http://${HOST}:${RDMP_SCENE_PORT}   (the scene prints its exact URL once it is up)"
exec .venv/bin/python -m server --scene --host "${HOST}" --port "${RDMP_PORT}"
