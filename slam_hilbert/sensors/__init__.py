"""Sensor data: laser scans and point clouds, their sampling into labelled points,
keyframes, and pose uncertainty carried to the points."""
