#!/bin/bash
# run-group.sh - the vcan test group (pytest -m vcan) inside the QEMU guest of
# run-in-guest.sh, where Linux's vcan0 is real.  Prints pytest's own output,
# then "vcan group: <pytest's pass/fail line>"; exits with pytest's status
# (or run-in-guest.sh's own 124/125/126: timeout, no exit status, setup failed).
#
#   .ci/vcan/run-group.sh            the group
#   .ci/vcan/run-group.sh --bench    the group, then bench/bench_vcan.py in the same guest
#
# HILRIG_TIMEOUT_SCALE (default 20) scales the rig's start-up deadlines and the
# tests' waits (HILRIG_TEST_TIMEOUT_SCALE) in the guest.
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd -P)
ROOT=$(cd "$HERE/../.." && pwd -P)
BENCH=0
[ "${1:-}" = --bench ] && BENCH=1
# the interpreter itself, not a shim (pyenv's shims are shell scripts: seconds each in the guest)
PY=$(cd "$ROOT" && python3 -c 'import sys; print(sys.executable)')
export HILRIG_TIMEOUT_SCALE=${HILRIG_TIMEOUT_SCALE:-20}
export HILRIG_VCAN_TIMEOUT=${HILRIG_VCAN_TIMEOUT:-1500}
cd "$ROOT"
exec "$HERE/run-in-guest.sh" bash -c '
  set -u
  cd "$1"
  export PATH="$(dirname "$2"):$PATH" PYTHONPATH="$1/.ci/vcan/guest-site${PYTHONPATH:+:$PYTHONPATH}"
  export HILRIG_TEST_TIMEOUT_SCALE="$HILRIG_TIMEOUT_SCALE"
  t0=$(date +%s)
  "$2" -m pytest -m vcan -n 0 -p no:cacheprovider -p no:hypothesispytest -q -rs \
    tests/test_bus_open.py tests/vcan 2>&1 | tee /tmp/vcan-group.out
  rc=${PIPESTATUS[0]}
  echo "vcan group: $(grep -E "(passed|failed|error|skipped|no tests ran)" /tmp/vcan-group.out | tail -1) (exit $rc, $(( $(date +%s) - t0 )) s in the guest)"
  if [ "$3" = 1 ]; then "$2" bench/bench_vcan.py || echo "bench_vcan: exit $?"; fi
  exit $rc
' vcan-group "$ROOT" "$PY" "$BENCH"
