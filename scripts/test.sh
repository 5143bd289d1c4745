#!/usr/bin/env bash
# Set up a fresh machine (scripts/setup.sh) and run the whole test suite against the
# colcon-installed package. Extra arguments go to pytest. Fails if no test ran.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
bash scripts/setup.sh || exit 1
VENV=${PERIWAVE_VENV:-$ROOT/.venv}
SITE=$(echo "$ROOT"/install/periwave_ros/lib/python3*/site-packages)
export PYTHONPATH="$SITE${PYTHONPATH:+:$PYTHONPATH}"
export AMENT_PREFIX_PATH="$ROOT/install/periwave_ros:$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export PATH="$ROOT/install/periwave_ros/lib/periwave_ros:$VENV/bin:$PATH"
echo "== pytest (package from $SITE)"
"$VENV/bin/pytest" -p no:cacheprovider --durations=25 test "$@"
status=$?
if [ "$status" = 5 ]; then
  echo "pytest collected no tests: that is a failure here" >&2
  exit 1
fi
exit "$status"
