#!/usr/bin/env bash
# Makes the side venv of the LIBERO bridge tests at DIR (robosuite 1.4.0 + MuJoCo 2.3.7, numpy < 2:
# LIBERO's versions, which cannot share a venv with ours) and checks that it renders offscreen.
#   bash .ci/robosuite_venv.sh DIR  ->  export GEOVLA_ROBOSUITE_PYTHON=DIR/bin/python
# Nothing is cached (--no-cache-dir): every CI run installs from the index, as a fresh machine would.
set -euo pipefail
dir=${1:?usage: robosuite_venv.sh DIR}
here=$(cd "$(dirname "$0")" && pwd)
python3 -m venv "$dir"
"$dir/bin/pip" install -q --no-cache-dir --no-deps -r "$here/robosuite_requirements.txt"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-${MUJOCO_GL:-egl}}
"$dir/bin/python" - <<'PY'
import mujoco, robosuite
env = robosuite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=True,
                     use_camera_obs=False, ignore_done=True, hard_reset=False)
env.reset()
rgb, depth = env.sim.render(width=16, height=16, camera_name="agentview", depth=True)
assert rgb.std() > 0 and 0 < depth.min() < 1, "offscreen rendering returned a blank frame"
print(f"robosuite {robosuite.__version__}, MuJoCo {mujoco.__version__}: Lift renders offscreen")
PY
