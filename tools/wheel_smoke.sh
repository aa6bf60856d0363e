#!/usr/bin/env bash
# A wheel is a complete install: build it, install it into a fresh venv outside the checkout, and
# run the installed `cdpr` from another folder (kinematics as JSON, then a 3 s demo). CI runs this
# after `make test`; by hand: `bash tools/wheel_smoke.sh` (needs .venv from make).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-python3}
work=$(mktemp -d "${TMPDIR:-/tmp}/cdpr-wheel-XXXXXX")
trap 'rm -rf "$work"' EXIT
echo "wheel: building in $work"
"$repo/.venv/bin/python" -m pip wheel -q --no-deps -w "$work/dist" "$repo" 2>"$work/build.err" || {
  cat "$work/build.err" >&2; exit 1; }
whl=$(ls "$work"/dist/cdpr_bridge-*.whl)
"$py" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q "$whl"
mkdir "$work/elsewhere"
cd "$work/elsewhere"
"$work/venv/bin/cdpr" ik --pose 0 0 1500 0 0 0 --json > ik.json
"$work/venv/bin/python" - ik.json <<'PY'
import json, math, sys
lengths = json.load(open(sys.argv[1]))["lengths_mm"]
assert len(lengths) == 8 and all(math.isfinite(x) and x > 0 for x in lengths), lengths
print(f"wheel: cdpr ik --json from another folder: 8 rope lengths, {min(lengths):.1f}-{max(lengths):.1f} mm")
PY
# The demo runs in real time. A host stall long enough to stop it (tests/host_stall.py `host_stop`: the
# master's `sync_stall`, or `tpdo_missing` while the simulator says it answered late) is said, and the demo
# runs again, up to 3 times. Three host stops in a row on a starved host still prove the install (config
# found, drives configured and homed, both files written) and say so; the fast suite's demo test checks
# the motion itself. Any other failure fails here.
demo() { "$work/venv/bin/cdpr" demo --duration 3 --out out --no-progress > demo.txt 2> demo.err; }
tries=0; rc=1; stop=""
while [ "$tries" -lt 3 ]; do
  tries=$((tries + 1)); rm -rf out; rc=0; demo || rc=$?
  stop=$(cd "$repo/tests" && "$repo/.venv/bin/python" -c '
import sys
from host_stall import host_stop
print(host_stop(int(sys.argv[1]), open(sys.argv[2]).read() + open(sys.argv[3]).read()) or "")' \
    "$rc" "$work/elsewhere/demo.txt" "$work/elsewhere/demo.err")
  [ -n "$stop" ] || break
  echo "wheel: the demo met a host stall (try $tries of 3, $stop): $(grep -m1 '^stopped:' demo.err)"
done
if [ -n "$stop" ]; then
  grep -q "configured 16 drives" demo.err && grep -q "homed 16 drives" demo.err \
    && test -s out/demo.rrd && test -s out/demo.log || {
    echo "wheel: cdpr demo stopped by the host before it had configured and homed the drives:" >&2
    tail -20 demo.err >&2; exit 1; }
  echo "wheel: 3 host stalls in a row; the installed demo found its config, configured and homed 16 drives" \
    "and wrote demo.rrd and demo.log; its motion was not checked here (the fast suite's demo test does)"
  exit 0
fi
[ "$rc" = 0 ] || { echo "wheel: cdpr demo failed (exit $rc):" >&2; tail -20 demo.err >&2; exit 1; }
grep -q "result *ok" demo.txt || { echo "wheel: demo summary has no 'result ok'" >&2; cat demo.txt >&2; exit 1; }
test -s out/demo.rrd && test -s out/demo.log
echo "wheel: cdpr demo from another folder: result ok, $(wc -l < out/demo.log) CAN log lines, $(stat -c %s out/demo.rrd) bytes of .rrd"
