"""The synthetic rig: a kinematic two-link arm, a sensor model and the 16-bit converter."""
