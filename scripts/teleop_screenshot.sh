#!/usr/bin/env bash
# A screenshot of `policystop teleop`'s pybullet window, key map and status on screen, taken on a
# private Xvfb display a few key presses into an episode (the keys go through the X server, as the
# test's do; nothing is kept). Installs what it needs on first use (Xvfb, xdotool, Mesa).
#
#   scripts/teleop_screenshot.sh [TASK] [OUT.png]     default: feeding docs/results/teleop/feeding-teleop.png
source "$(dirname "$0")/bootstrap.sh"
install_python_env
install_system_packages
cd "$ROOT"

TASK="${1:-feeding}"
OUT="${2:-docs/results/teleop/$TASK-teleop.png}"
WORK="$(mktemp -d)"
XVFB="" APP=""
cleanup() {
  [ -n "$APP" ] && kill "$APP" 2>/dev/null
  [ -n "$XVFB" ] && kill "$XVFB" 2>/dev/null
  wait 2>/dev/null
  rm -rf "$WORK"
}
trap cleanup EXIT

wait_for() {  # wait_for FILE PATTERN SECONDS
  local deadline=$((SECONDS + $3))
  until grep -q "$2" "$1" 2>/dev/null; do
    [ "$SECONDS" -lt "$deadline" ] || { log "timed out waiting for '$2' in $1"; cat "$1" >&2; exit 1; }
    sleep 0.2
  done
}

# Xvfb picks a free display number itself and writes it to fd 3.
Xvfb -displayfd 3 -screen 0 1280x1024x24 -nolisten tcp 3>"$WORK/display" 2>"$WORK/xvfb.log" &
XVFB=$!
wait_for "$WORK/display" '[0-9]' 30
DISPLAY=":$(tr -dc 0-9 <"$WORK/display")"
export DISPLAY
log "Xvfb on $DISPLAY; starting policystop teleop --task $TASK"

policystop teleop --task "$TASK" --out "$WORK/teleop.zarr" >"$WORK/stdout" 2>"$WORK/stderr" &
APP=$!
wait_for "$WORK/stdout" ': ready' 120
WINDOW="$(xdotool search --sync --name 'Bullet Physics' | head -1)"
xdotool windowfocus --sync "$WINDOW"

# A few steps of an episode, so that the status line shows one running.
xdotool keydown Up; sleep 1.2; xdotool keyup Up
xdotool keydown q; sleep 0.4; xdotool keyup q
sleep 1.5

eval "$(xdotool getwindowgeometry --shell "$WINDOW")"  # X, Y, WIDTH, HEIGHT
mkdir -p "$(dirname "$OUT")"
python - "$DISPLAY" "$X" "$Y" "$WIDTH" "$HEIGHT" "$OUT" <<'EOF'
import sys

from PIL import ImageGrab

display, x, y, width, height, out = sys.argv[1], *map(int, sys.argv[2:6]), sys.argv[6]
ImageGrab.grab(bbox=(x, y, x + width, y + height), xdisplay=display).save(out)
EOF
xdotool key Escape
wait "$APP" && APP=""
log "wrote $OUT (${WIDTH}x${HEIGHT})"
