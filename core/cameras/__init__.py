"""Calibrated cameras: the camera model and rig, calibration, triangulation, correspondence."""
