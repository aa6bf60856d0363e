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
# The demo runs in real time: a host stall long enough to stop it (`sync_stall`, the master's own stop
# doing its job) is said, and the demo runs once more, which must then pass (as the real-time tests do).
demo() { "$work/venv/bin/cdpr" demo --duration 3 --out out --no-progress > demo.txt 2> demo.err; }
rc=0; demo || rc=$?
if [ "$rc" = 3 ] && grep -q "^stopped: sync_stall" demo.err; then
  echo "wheel: the demo met a host stall: $(grep '^stopped: sync_stall' demo.err); running it once more"
  rm -rf out; rc=0; demo || rc=$?
fi
[ "$rc" = 0 ] || { echo "wheel: cdpr demo failed (exit $rc):" >&2; tail -20 demo.err >&2; exit 1; }
grep -q "result *ok" demo.txt || { echo "wheel: demo summary has no 'result ok'" >&2; cat demo.txt >&2; exit 1; }
test -s out/demo.rrd && test -s out/demo.log
echo "wheel: cdpr demo from another folder: result ok, $(wc -l < out/demo.log) CAN log lines, $(stat -c %s out/demo.rrd) bytes of .rrd"
