"""Everything that touches a robot: drivers, kinematics, trajectories, safety and the control loop."""
