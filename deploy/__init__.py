"""Everything that touches a robot: drivers (mock and real), cameras, scene and task, kinematics, trajectories, safety
and the control loop."""

import fame.startup  # first: Ctrl-C while fame-deploy starts ends it quietly

# isort: split
import fame.gl  # noqa: F401  (the GL backend, EGL or OSMesa, before anything here imports mujoco)
