"""Physical constants shared by conversion, simulation and estimation (SI units)."""

import math

G = 9.80665               # standard gravity, m/s^2 per g
DEG = math.pi / 180.0     # rad per deg
