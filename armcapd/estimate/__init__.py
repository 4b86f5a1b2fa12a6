"""Estimation: calibration, tare, and the numba kernels shared by ``run`` and ``process``."""
