"""Camera intrinsics and camera-to-robot (hand-eye) calibration."""
