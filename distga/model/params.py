"""Fixed parameters of the seed paper's half-car model (SI units).

Everything here follows ``docs/model.md`` (the resolved reading of Baumal, McPhee and
Calamai, 1998). Coordinates are ordered ``q = (q1, q2, q3, q4, q5)``:
seat vertical [m], body vertical at its centre of mass [m], rear wheel vertical [m],
front wheel vertical [m], body pitch [rad]. The state is ``y = (q, q')``.
"""

from __future__ import annotations

import math

# Masses [kg] and pitch inertia [kg m^2]
M1 = 132.0
M2 = 2040.0
I2 = 4630.0
MT = 44.0

# Tyre stiffness [N/m] and damping [N s/m]
KT = 262700.0
CT = 876.0

# Geometry [m]: seat mount zs = q2 - B*q5, rear zr = q2 + A*q5, front zf = q2 - (B+D)*q5
A = 2.03
B = 0.25
D = 0.76
WHEELBASE = A + B + D

# Road [m], [m/s]
H = 0.102
V = 24.4
LAMBDAS = (24.4, 3.05)
TAU = WHEELBASE / V

# Analysis
T_END = 5.0
DT = 0.0025

# Constraint limits [m] for g2..g6 and the acceleration bound of g1 [m/s^2]
ACC_LIMIT = 10.3
TYRE_LIMIT = 0.0508
SEAT_LIMIT = 0.0508
SPACE_LIMIT = 0.127

# Design variables in the paper's order, with Table 1 bounds
ACTIVE_NAMES = ("k1", "c1", "k3", "c3", "cr", "k4", "c4", "cf")
PASSIVE_NAMES = ("k1", "c1", "k3", "c3", "k4", "c4")
TABLE1_BOUNDS = {
    "k1": (8756.0, 87563.0),
    "c1": (350.0, 8756.0),
    "k3": (35025.0, 175127.0),
    "k4": (35025.0, 175127.0),
    "c3": (875.0, 14010.0),
    "c4": (875.0, 14010.0),
    "cr": (8756.0, 140101.0),
    "cf": (8756.0, 140101.0),
}


def omega(wavelength: float) -> float:
    """Forcing frequency ``2 pi V / lambda`` [rad/s] of a road profile of length ``lambda`` [m]."""
    return 2.0 * math.pi * V / wavelength
