#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite. Graph tests start real node processes
# over DDS; each test uses its own ROS_DOMAIN_ID and localhost-only discovery.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export MPLBACKEND=Agg
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@" test
