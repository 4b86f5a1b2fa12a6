"""Comparison with optical motion capture (Vicon): import, time sync, alignment, metrics, figures."""
