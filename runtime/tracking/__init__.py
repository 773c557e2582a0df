"""The tracking pipeline as pure functions: moments -> ellipse -> 3D -> gaze."""
