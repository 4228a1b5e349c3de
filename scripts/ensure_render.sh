#!/usr/bin/env bash
# Make sure MuJoCo can render offscreen: EGL on a machine with an NVIDIA GPU, OSMesa (software) elsewhere.
# Installs Debian's libosmesa6 when it is missing and we are root; otherwise prints the command to run.
set -euo pipefail
python="${1:-python3}"
if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  backend=egl
else
  backend=osmesa
fi
probe() {
  MUJOCO_GL=$backend PYOPENGL_PLATFORM=$backend "$python" - <<'PY'
import mujoco
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><light pos='0 0 1'/><geom size='.1'/></worldbody></mujoco>")
model.vis.quality.shadowsize = 0  # shadows cost ~10x on a software renderer
with mujoco.Renderer(model, 32, 32) as r:
    r.update_scene(mujoco.MjData(model))
    assert r.render().shape == (32, 32, 3)
PY
}
if probe 2>/dev/null; then
  echo "headless rendering: MUJOCO_GL=$backend works"
  exit 0
fi
if [ "$backend" = osmesa ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing libosmesa6 for software rendering (apt-get)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
    probe && { echo "headless rendering: MUJOCO_GL=osmesa works"; exit 0; }
  else
    echo "MuJoCo cannot render offscreen: run   sudo apt-get update && sudo apt-get install -y libosmesa6   then retry" >&2
    exit 1
  fi
fi
echo "MuJoCo cannot render with MUJOCO_GL=$backend; the error follows:" >&2
probe
