"""Episodes on disk, the windowed training dataset over them, and normalisation."""
