"""Calibration of the cell: eye-to-hand hand-eye (ArUco marker on the gripper), nine-point plane
fit, and the pixel -> robot base conversion the sorting loop uses."""
