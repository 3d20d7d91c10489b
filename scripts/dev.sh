#!/usr/bin/env bash
# One entry point for a fresh machine: creates .venv if missing, installs the pinned requirements and this
# package, sets a loopback-only ROS 2 environment, then runs the main job or the tests.
#
#   scripts/dev.sh experiment [ARGS...]   the main job (simulated experiments, recorded, with report)
#   scripts/dev.sh test [PYTEST ARGS...]  lint (ruff), types (mypy on the cores) and the test suite
#   scripts/dev.sh bench                  the benchmarks in bench/
#   scripts/dev.sh env CMD...             any command inside the environment
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"

py="${PYTHON:-}"
if [ -z "$py" ]; then
  if command -v python3.11 >/dev/null 2>&1; then py=python3.11; else py=python3; fi
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "[dev] creating $venv with $py" >&2
  "$py" -m venv "$venv"
fi
stamp="$venv/.requirements.sha256"
want="$(cat requirements.txt setup.py package.xml | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[dev] installing pinned requirements (first run takes about a minute)" >&2
  quiet_pip() {  # pip, without its harmless "WARNING: Location ... is ignored" lines; fails if pip fails
    local log rc=0
    log="$(mktemp)"
    "$venv/bin/python" -m pip "$@" >"$log" 2>&1 || rc=$?
    grep -v -E "^WARNING: Location .* is ignored" "$log" >&2 || true
    rm -f "$log"
    return "$rc"
  }
  quiet_pip install -q --disable-pip-version-check -r requirements.txt \
    || { echo "[dev] installing requirements.txt failed" >&2; exit 1; }
  quiet_pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . \
    || { echo "[dev] installing this package (pip install -e .) failed" >&2; exit 1; }
  "$venv/bin/python" -c "import rclpy, pinocchio, mcap, numpy, dual_space_controller, sim_plant" \
    || { echo "[dev] the environment is broken: rclpy/pinocchio/mcap/this package do not import" >&2; exit 1; }
  [ -x "$venv/bin/simulate" ] || { echo "[dev] console scripts were not installed" >&2; exit 1; }
  echo "$want" > "$stamp"
fi

# ROS 2 environment: DDS stays on loopback, always.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 100 ))}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export AMENT_PREFIX_PATH="$venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export ROS_LOG_DIR="${ROS_LOG_DIR:-$root/out/ros_logs}"
export MPLBACKEND=Agg
export PATH="$venv/bin:$PATH"

cmd="${1:-}"; shift || true
case "$cmd" in
  experiment)
    exec "$venv/bin/python" -m dual_space_controller.tools.main_job "$@"
    ;;
  test)
    echo "[dev] ruff" >&2
    "$venv/bin/ruff" check dual_space_controller sim_plant test bench
    echo "[dev] mypy (strict on the cores)" >&2
    "$venv/bin/mypy"
    echo "[dev] pytest" >&2
    exec "$venv/bin/python" -m pytest "$@"
    ;;
  bench)
    for b in bench/bench_*.py; do echo "== $b"; "$venv/bin/python" "$b" "$@"; done
    ;;
  env)
    exec "$@"
    ;;
  *)
    echo "usage: scripts/dev.sh experiment|test|bench|env [ARGS...]" >&2
    exit 2
    ;;
esac
