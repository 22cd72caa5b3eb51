#!/usr/bin/env bash
# Create the virtual environment of one ROS 2 distribution (if missing) and install the
# project with everything it needs on a machine without ROS 2. Idempotent: a second run
# only checks.
#
#   QGC_ROS_DISTRO=kilted (default)  .venv        requirements-kilted.txt  constraints-kilted.txt
#   QGC_ROS_DISTRO=jazzy             .venv-jazzy  requirements-jazzy.txt   constraints-jazzy.txt
#
# The constraints file pins every package to a tested version, so a fresh install is
# reproducible: Kilted's holds the newest numpy/scipy of the supported range, Jazzy's the
# oldest (CI tests both ends). QGC_CONSTRAINTS=FILE uses another, QGC_CONSTRAINTS=none
# none (the newest versions the ranges in requirements.txt allow). QGC_VENV=DIR puts the
# environment elsewhere.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
distro="${QGC_ROS_DISTRO:-kilted}"
case "$distro" in
  kilted) venv_default=.venv ;;
  jazzy) venv_default=.venv-jazzy ;;
  *) echo "setup: QGC_ROS_DISTRO must be kilted or jazzy, got '$distro'" >&2; exit 2 ;;
esac
venv="${QGC_VENV:-$venv_default}"
req="requirements-$distro.txt"
constraints="${QGC_CONSTRAINTS:-constraints-$distro.txt}"
pip_args=(-r "$req" -r requirements-dev.txt)
hashed=(requirements.txt "$req" requirements-dev.txt setup.py)
if [ "$constraints" != none ]; then
  [ -f "$constraints" ] || { echo "setup: no constraints file '$constraints'" >&2; exit 2; }
  pip_args+=(-c "$constraints")
  hashed+=("$constraints")
fi
py="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$py" -m venv "$venv"
fi
stamp="$venv/.qgc-installed"
want="$( { echo "$distro $constraints"; cat "${hashed[@]}"; } | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "${pip_args[@]}" 2>&1 \
    | { grep -v "^WARNING: Location 'file:" || true; }
  # --no-build-isolation: the editable install needs no download (setuptools and wheel
  # are in the environment)
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps \
    --no-build-isolation -e . 2>&1 | { grep -v "^WARNING: Location 'file:" || true; }
  echo "$want" > "$stamp"
fi
"$venv/bin/python" -c "import rclpy, numpy, scipy, pymavlink, rosbags, quad_geometric_control" \
  || { echo "setup: import check failed in $venv" >&2; exit 1; }
versions="$("$venv/bin/python" -c "
import numpy, scipy
from importlib.metadata import version
print(f'rclpy {version(\"ros-rclpy\")}, numpy {numpy.__version__}, scipy {scipy.__version__}')")"
echo "setup: $venv ready for ROS 2 $distro ($("$venv/bin/python" --version), $versions)"
