"""Everything that touches a robot: drivers (mock and real), cameras, scene and task, kinematics, trajectories, safety
and the control loop."""

import fame.sim  # noqa: F401  (picks MuJoCo's GL backend, EGL or OSMesa, before anything imports mujoco)
