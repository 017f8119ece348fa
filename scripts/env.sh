# Sourced by the Makefile: the project's environment (system ROS if present, then .venv).
if [ -f /opt/ros/jazzy/setup.bash ]; then . /opt/ros/jazzy/setup.bash; fi
. "$(dirname "${BASH_SOURCE[0]}")/../.venv/bin/activate"
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
