"""Simulated worlds and logs with their ground truth, in 2D and 3D, and the stress logs."""
