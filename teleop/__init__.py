"""People (and a scripted stand-in) commanding the robot, and recording episodes."""
