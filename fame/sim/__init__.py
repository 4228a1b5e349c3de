"""Simulation: Meta-World with the paper's factors, and the scripted-policy data collection built on it."""

import fame.gl  # noqa: F401  (the GL backend, before any of these modules imports mujoco)
