"""LeRobot datasets in and out: the kit's episodes as LeRobot v3.0 on disk, and back."""
