#!/usr/bin/env bash
# Make docs/img/viewer.png: a screenshot of the Rerun viewer showing a `cdpr demo` recording.
# One-off documentation helper (the viewer screenshots of docs/img), not part of the install or the test suite.
#
# Usage:  tools/screenshot_viewer.sh [RECORDING.rrd] [OUT.png]
#   RECORDING  default: run `cdpr demo` into a temporary folder and use its demo.rrd
#   OUT        default: docs/img/viewer.png
# Environment:
#   SHOT_PORT   gRPC port of the private viewer (default 9899; 9876 is the viewer's usual one)
#   SHOT_SIZE   viewer size in logical points (default 1600x900)
#   SHOT_WIDTH  width of the written PNG in pixels (default 1400); the PNG is kept < 500 KB
#   SHOT_EYE, SHOT_TARGET  3D camera position and look-at point, "x,y,z" in mm (world frame);
#               defaults suit config/skatebot.yaml (frame 3 m high, platform near z = 1.3 m)
#
# How: no display or GPU is needed. The viewer (rerun-sdk 0.41, a wgpu app) runs with
# `--headless` on Mesa's lavapipe (software Vulkan), bound to 127.0.0.1 on a private port; the
# experimental `rerun.experimental.ViewerClient` opens the recording, waits until it is loaded,
# puts the time cursor on the middle cycle (paused), collapses the time panel and hides the side
# panels, moves the 3D camera closer (a blueprint edit in the viewer only; the .rrd is not
# changed), and asks the viewer to save its own screenshot. ImageMagick scales it to SHOT_WIDTH
# and quantises it to a 256-colour PNG.
# Needs (Debian, root):  apt-get install mesa-vulkan-drivers imagemagick
# (Xvfb is not needed: under Xvfb the viewer's window stays black with lavapipe, while its own
# headless screenshot path renders correctly.)
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
py="$here/.venv/bin/python"
rerun_bin="$here/.venv/bin/rerun"
cdpr_bin="$here/.venv/bin/cdpr"
rrd=${1:-}
out=${2:-$here/docs/img/viewer.png}
port=${SHOT_PORT:-9899}
size=${SHOT_SIZE:-1600x900}
width=${SHOT_WIDTH:-1400}
eye=${SHOT_EYE:-2900,-4000,2400}
target=${SHOT_TARGET:-0,0,1300}

die() { echo "screenshot_viewer: $*" >&2; exit 1; }
num='-?[0-9]+(\.[0-9]*)?'
for kv in "SHOT_EYE=$eye" "SHOT_TARGET=$target"; do
  [[ ${kv#*=} =~ ^$num,$num,$num$ ]] || die "${kv%%=*}='${kv#*=}': expected three numbers x,y,z in mm"
done
[[ $size =~ ^[0-9]+x[0-9]+$ ]] || die "SHOT_SIZE='$size': expected WIDTHxHEIGHT, e.g. 1600x900"
[[ $width =~ ^[0-9]+$ ]] || die "SHOT_WIDTH='$width': expected a width in pixels"
[[ $port =~ ^[0-9]+$ ]] || die "SHOT_PORT='$port': expected a port number"

[ -x "$rerun_bin" ] || die "no viewer at $rerun_bin (create the virtualenv first: make test-fast)"
icd=""
for f in /usr/share/vulkan/icd.d/lvp_icd.x86_64.json /usr/share/vulkan/icd.d/lvp_icd.*.json; do
  [ -f "$f" ] && { icd=$f; break; }
done
[ -n "$icd" ] || die "no lavapipe Vulkan driver (/usr/share/vulkan/icd.d/lvp_icd.*.json): apt-get install mesa-vulkan-drivers"
command -v convert >/dev/null || die "no ImageMagick 'convert': apt-get install imagemagick"

work=$(mktemp -d /tmp/cdpr-shot.XXXXXX)
viewer_pid=""
cleanup() {
  if [ -n "$viewer_pid" ] && kill -0 "$viewer_pid" 2>/dev/null; then
    kill "$viewer_pid" 2>/dev/null || true
    wait "$viewer_pid" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT

if [ -z "$rrd" ]; then
  echo "screenshot_viewer: running cdpr demo into $work/demo"
  mkdir -p "$work/demo"
  # cdpr demo exits non-zero when the run stops on a fault; the recording is still written.
  # On a busy machine the simulated drives can miss heartbeats: re-run for a clean picture.
  demo_rc=0
  (cd "$work/demo" && "$cdpr_bin" demo --out "$work/demo" --no-progress) || demo_rc=$?
  [ "$demo_rc" = 0 ] || echo "screenshot_viewer: warning: cdpr demo exited $demo_rc (the run stopped" \
    "early); the screenshot shows that recording" >&2
  rrd="$work/demo/demo.rrd"
fi
[ -f "$rrd" ] || die "recording not found: $rrd"
rrd=$(cd "$(dirname "$rrd")" && pwd)/$(basename "$rrd")

export CI=true                      # no usage analytics from the viewer
export WGPU_BACKEND=vulkan VK_ICD_FILENAMES="$icd"
export XDG_RUNTIME_DIR="$work/xdg"; mkdir -m 700 "$XDG_RUNTIME_DIR"
unset DISPLAY WAYLAND_DISPLAY

# Run the viewer binary itself (not the Python launcher) so that $! is the process to stop.
viewer_exe=$("$py" -c 'import os, rerun_cli; print(os.path.join(os.path.dirname(rerun_cli.__file__), "rerun"))')
[ -x "$viewer_exe" ] || viewer_exe=$rerun_bin
"$viewer_exe" --headless --renderer vulkan --bind 127.0.0.1 --port "$port" --window-size "$size" \
  --hide-welcome-screen >"$work/viewer.log" 2>&1 &
viewer_pid=$!

if ! "$py" - "$rrd" "$work/raw.png" "$port" "$viewer_pid" "$eye" "$target" <<'EOF'
"""Drive the headless viewer: open the recording, seek to its middle cycle, save a screenshot."""
import os
import sys
import time

from rerun.experimental import ViewerClient

rrd, shot, port, pid = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])


def vec3(text: str, name: str) -> list[float]:
    """Parse "x,y,z" (mm) from an environment setting, or exit naming the setting."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3:
        sys.exit(f"screenshot_viewer: {name}={text!r}: expected three numbers x,y,z in mm")
    return v


eye, target = vec3(sys.argv[5], "SHOT_EYE"), vec3(sys.argv[6], "SHOT_TARGET")


def alive() -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


deadline = time.monotonic() + 60
client = None
while client is None:
    if not alive():
        sys.exit("screenshot_viewer: the viewer exited at start-up (see its log below)")
    try:
        client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
        client.get_state()
    except Exception as exc:  # not listening yet
        client = None
        if time.monotonic() > deadline:
            sys.exit(f"screenshot_viewer: no viewer answering on port {port}: {exc}")
        time.sleep(0.5)

client.open(rrd)
deadline = time.monotonic() + 120
while True:
    state = client.get_state()
    rec = next((r for r in state.recordings if r.store_id == state.active_recording), None)
    cycle = None if rec is None else next((t for t in rec.timelines if t.name == "cycle"), None)
    if not state.loading and cycle is not None and cycle.end is not None:
        break
    if time.monotonic() > deadline:
        sys.exit(f"screenshot_viewer: {rrd} did not finish loading in 120 s (no 'cycle' timeline?)")
    time.sleep(0.5)

middle = (cycle.start + cycle.end) // 2
print(f"screenshot_viewer: cycles {cycle.start}..{cycle.end}, cursor at {middle}")
# The recording's own blueprint (bridge/telemetry/blueprint.py), edited in this viewer only.
blueprint = client.get_blueprint()
layout = blueprint.blueprint
layout.setdefault("/time_panel", {}).setdefault("TimePanelBlueprint", {})["state"] = "Collapsed"
views_3d = [k for k, v in layout.items() if v.get("ViewBlueprint", {}).get("class_identifier") == "3D"]
for key in views_3d:
    layout[key + "/EyeControls3D"] = {"EyeControls3D": {"position": eye, "look_target": target,
                                                        "eye_up": [0.0, 0.0, 1.0]}}
if not views_3d:
    print("screenshot_viewer: warning: the blueprint has no 3D view")
client.set_blueprint(layout, store_id=blueprint.store_id)
client.set_time("cycle", sequence=middle, play_state="paused")
for command in ("ui.toggle_blueprint_panel", "ui.toggle_selection_panel"):
    client.run_command(command)
time.sleep(3)  # let a few frames render with the new cursor and layout
for view in client.get_state().views:
    for report in view.reports:
        print(f"screenshot_viewer: view {view.name!r}: {report.severity}: {report.summary}")
client.save_screenshot(shot)
EOF
then
  tail -20 "$work/viewer.log" >&2
  die "screenshot failed"
fi

[ -s "$work/raw.png" ] || die "the viewer wrote no screenshot"
mean=$(convert "$work/raw.png" -colorspace Gray -format '%[fx:mean]' info:)
"$py" -c "import sys; sys.exit(0 if float('$mean') > 0.02 else 1)" || die "screenshot is blank (mean grey $mean)"
mkdir -p "$(dirname "$out")"
convert "$work/raw.png" -resize "${width}x>" -strip -colors 256 "PNG8:$out"
bytes=$(stat -c %s "$out")
if [ "$bytes" -ge 512000 ]; then
  convert "$work/raw.png" -resize "$((width * 3 / 4))x>" -strip -colors 128 "PNG8:$out"
  bytes=$(stat -c %s "$out")
fi
echo "screenshot_viewer: wrote $out ($(identify -format '%wx%h' "$out"), $((bytes / 1024)) KB)"
