#!/usr/bin/env bash
# Set up (if needed) and run the main job: the paper's helix through the ROS graph on the
# LGVI simulator, recorded to a bag, with figures and metrics. Output: out/helix/ (or $1).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
bash scripts/setup.sh
# QGC_ROS_DISTRO=jazzy: the Jazzy venv (scripts/setup.sh)
venv=.venv; [ "${QGC_ROS_DISTRO:-kilted}" = jazzy ] && venv=.venv-jazzy
out="${1:-out/helix}"
rm -rf "$out"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
"$venv/bin/qgc-bringup" config/paper_helix.yaml --out "$out" --timeout 600
"$venv/bin/qgc-sim" config/paper_helix.yaml --out "$out/offline"
echo "main job done: bag $out/bag, figures and metrics in $out (offline run in $out/offline)"
