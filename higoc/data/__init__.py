"""Offline data: datasets collected by behaviour policies, and goal-conditioned relabelling."""
