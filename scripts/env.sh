# Sourced by the Makefile: the project's environment (system ROS if present, then .venv).
if [ -f /opt/ros/jazzy/setup.bash ]; then . /opt/ros/jazzy/setup.bash; fi
. "$(dirname "${BASH_SOURCE[0]}")/../.venv/bin/activate"
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
# results FILE CMD...: CMD's stdout into FILE, whole or not at all (a failed command inside CMD leaves no
# half-written results file behind, and a file from before stays as it was), then shown. Call it as a plain
# command, not inside `if` or `||`: there bash ignores -e in the whole of CMD. For scripts writing docs/results/.
results() {
  local out=$1 rc had_e=; shift
  [[ $- == *e* ]] && had_e=1
  # A subshell with -e of its own, so that CMD stops at its first failure.
  set +e; ( set -e; "$@" ) > "$out.partial"; rc=$?
  [[ -n $had_e ]] && set -e
  if (( rc == 0 )); then mv "$out.partial" "$out"; cat "$out"; else rm -f "$out.partial"; return "$rc"; fi
}
