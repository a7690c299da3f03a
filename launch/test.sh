#!/usr/bin/env bash
# Run the test suite: first-use setup (skips what is done), `ruff check .`, then pytest from
# the repo root.
# Extra arguments go to pytest, e.g. `bash launch/test.sh tests/test_config.py -x`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
cd "$ROOT"
bash "$ROOT/launch/setup.sh"
if [[ $# -eq 0 ]]; then  # the whole suite: lint first (ruff, configured in pyproject.toml)
  echo "[test] .venv/bin/ruff check ."
  "$ROOT/.venv/bin/ruff" check .
fi
echo "[test] MUJOCO_GL=egl LP_NUM_THREADS=1 OMP_NUM_THREADS=1 .venv/bin/python -m pytest -q $*"
exec env MUJOCO_GL=egl LP_NUM_THREADS=1 OMP_NUM_THREADS=1 "$ROOT/.venv/bin/python" -m pytest -q "$@"
