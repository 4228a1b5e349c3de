"""Importing the simulator before the policy must not crash (Mesa's and triton's LLVM clash in the other order)."""

import os
import subprocess
import sys


def test_simulation_then_policy_imports_in_one_process():
    code = "import fame.sim.collect, fame.models.policy; print('ok')"
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180, env=env)
    assert run.returncode == 0, (run.returncode, run.stderr[-1500:])
    assert run.stdout.strip() == "ok"
