#!/usr/bin/env bash
# Set up (if needed) and run the main job: the paper's helix through the ROS graph on the
# LGVI simulator, twice — as the paper prints it (ideal actuators: the plant takes f and
# tau, config/paper_helix.yaml) and with real rotor limits (config/paper_helix_rotors.yaml)
# — each recorded to a bag with figures and metrics, the offline core run beside it, and
# the two side by side. Output: out/helix/ (or $1).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
bash scripts/setup.sh
# QGC_ROS_DISTRO=jazzy: the Jazzy venv (scripts/setup.sh)
venv=.venv; [ "${QGC_ROS_DISTRO:-kilted}" = jazzy ] && venv=.venv-jazzy
out="${1:-out/helix}"
rm -rf "$out"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
for run in ideal:paper_helix rotors:paper_helix_rotors; do
  name="${run%%:*}"; cfg="config/${run#*:}.yaml"
  "$venv/bin/python" -m quad_geometric_control.tools.bringup "$cfg" --out "$out/$name" --timeout 600
  "$venv/bin/python" -m quad_geometric_control.tools.sim_cli "$cfg" --out "$out/$name/offline"
done
"$venv/bin/python" -m quad_geometric_control.tools.side_by_side "$out/ideal" "$out/rotors" \
  --labels "paper as printed (ideal actuators)" "with rotor limits" --out "$out"
echo "main job done: $out/ideal and $out/rotors (bag/, figures, metrics.json; offline run in" \
     "offline/), side by side in $out/side_by_side.png and $out/side_by_side.md"
