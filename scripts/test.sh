#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite on each ROS 2 distribution:
#
#   bash scripts/test.sh                         Kilted (.venv), then Jazzy (.venv-jazzy)
#   QGC_ROS_DISTRO=jazzy bash scripts/test.sh    one of them
#   bash scripts/test.sh -k recorder             pytest options go to every run
#
# Kilted runs with the newest numpy/scipy of the supported range (constraints-kilted.txt),
# Jazzy with the oldest (constraints-jazzy.txt). Graph tests start real node processes
# over DDS; each test uses its own ROS_DOMAIN_ID and localhost-only discovery. The two
# installs run side by side, the two suites one after the other (each suite takes both
# cores). One summary line per distribution, then the total; the status is non-zero if
# any run failed.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
read -r -a distros <<< "${QGC_ROS_DISTRO:-kilted jazzy}"
logs="$(mktemp -d)"
trap 'rm -rf "$logs"' EXIT

venv_of() { case "$1" in kilted) echo "${QGC_VENV:-.venv}" ;; jazzy) echo "${QGC_VENV:-.venv-jazzy}" ;; esac; }

# installs in parallel (mostly downloads and unpacking)
pids=()
for d in "${distros[@]}"; do
  QGC_ROS_DISTRO="$d" bash scripts/setup.sh > "$logs/setup-$d.log" 2>&1 &
  pids+=($!)
done
status=0
for i in "${!distros[@]}"; do
  if ! wait "${pids[$i]}"; then
    echo "setup of ${distros[$i]} failed:" >&2; cat "$logs/setup-${distros[$i]}.log" >&2
    status=1
  else
    tail -n 1 "$logs/setup-${distros[$i]}.log"
  fi
done
[ "$status" = 0 ] || exit "$status"

export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export MPLBACKEND=Agg
summary=()
for d in "${distros[@]}"; do
  py="$(venv_of "$d")/bin/python"
  echo "== ROS 2 $d: pytest ($py)"
  t0=$SECONDS
  rc=0
  # one rerun of a failed test: the graph and MAVLink tests run in real time over DDS on
  # shared cores (a rerun shows as R in the log; a deterministic failure fails both runs)
  "$py" -m pytest -q -p no:cacheprovider --reruns 1 --reruns-delay 2 --durations=15 \
    --junitxml="$logs/junit-$d.xml" "$@" test || rc=$?
  # pytest exit 5 = no test collected (a -k that matches nothing): not a pass
  [ "$rc" = 0 ] || status=1
  summary+=("$("$py" - "$logs/junit-$d.xml" "$d" "$((SECONDS - t0))" "$rc" <<'EOF'
import sys
import xml.etree.ElementTree as ET
path, distro, secs, rc = sys.argv[1:]
try:
    root = ET.parse(path).getroot()
    s = root if root.tag == 'testsuite' else root.find('testsuite')
    n, f, e, k = (int(s.get(a, 0)) for a in ('tests', 'failures', 'errors', 'skipped'))
except (OSError, ET.ParseError, AttributeError):
    n = f = e = k = 0
    f = 1 if rc != '0' else 0
import numpy, scipy
print(f'{distro}: numpy {numpy.__version__}, scipy {scipy.__version__}, {secs} s, exit {rc}')
print(f'{distro}: {n - f - e - k} passed, {f + e} failed, {k} skipped')
EOF
)")
done
echo
printf '%s\n' "${summary[@]}"
if [ "${#summary[@]}" -gt 1 ]; then
  printf '%s\n' "${summary[@]}" | awk '$3 == "passed," {p += $2; f += $4; s += $6}
    END {printf "all: %d passed, %d failed, %d skipped\n", p, f, s}'
fi
exit "$status"
