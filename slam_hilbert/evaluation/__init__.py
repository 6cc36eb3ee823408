"""Scoring maps and trajectories: AUC, NLL, ATE, relations, and the AUC protocols."""
