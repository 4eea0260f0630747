#!/usr/bin/env bash
# Create .venv and install bridge-policy with everything the demo and the tests need.
# Idempotent: a second run only checks.  Torch is pinned to the CPU build (a plain `torch` pulls
# a multi-GB CUDA build); GPU users install their own torch first and skip this script.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
stamp=.venv/.bridge-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ scripts/constraints-cpu.txt -nt "$stamp" ]; then
  python -m pip install -q --upgrade pip >/dev/null
  python -m pip install -q -c scripts/constraints-cpu.txt "torch==2.13.0"
  python -m pip install -q -c scripts/constraints-cpu.txt -e ".[dev,faiss]"
  # openpi-client proves wire compatibility in the tests.  It declares numpy<2 but runs on numpy 2,
  # so it goes in without its declared dependencies; what it imports is installed here with numpy
  # held at the version already present (typing_extensions is imported but not declared); pip's
  # note that openpi-client wants numpy<2 is expected.  Any failure here stops the set-up, so CI
  # never runs without the client and skips its test.
  numpy_version=$(python -c "import numpy; print(numpy.__version__)")
  python -m pip install -q --no-deps "openpi-client==0.1.2"
  python -m pip install -q -c scripts/constraints-cpu.txt "numpy==$numpy_version" \
    "dm-tree>=0.1.8" "msgpack>=1.0.5" "pillow>=9" "typing_extensions>=4" "websockets>=11"
  python -c "import openpi_client.websocket_client_policy, openpi_client.action_chunk_broker" \
    || { echo "error: openpi-client is installed but does not import" >&2; exit 1; }
  touch "$stamp"
fi
# Offscreen rendering for camera observations (optional: low-dim runs need none of it).
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && apt-get install -y -qq libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null) \
      || echo "note: could not install Mesa; rendered observations will be unavailable"
  fi
fi
