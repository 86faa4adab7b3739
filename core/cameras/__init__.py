"""Calibrated cameras (issue J): rig files, calibration, triangulation, correspondence."""
