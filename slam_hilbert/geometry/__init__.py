"""Rigid-body transforms in the plane (SE(2)) and in space (SE(3))."""
