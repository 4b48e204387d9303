"""A user's own problem: the spring and damper of a 2-DOF quarter car over a bump. Run it
with this folder on every rank's path (quarter-car.toml names the class), from the repository:
    PYTHONPATH=examples mpiexec -n 2 distga run examples/quarter-car.toml --out qc.h5
"""

from types import SimpleNamespace

import numpy as np


class QuarterCar:
    """Minimise the peak body acceleration [m/s^2] over a cosine bump, with at most
    ``travel`` [m] of suspension travel and the tyre never leaving the road."""

    names = ("ks", "cs")  # spring [N/m], damper [N s/m]
    lower = np.array([10e3, 500.0])
    upper = np.array([80e3, 6000.0])

    def __init__(self, body=300.0, wheel=40.0, tyre=200e3, bump=0.05, travel=0.08, dt=2e-3):
        self.mb, self.mw, self.kt = body, wheel, tyre  # [kg], [kg], [N/m]
        self.bump, self.travel, self.dt = bump, travel, dt  # [m], [m], [s]

    def evaluate(self, X):
        ks, cs, n, dt = X[:, 0], X[:, 1], len(X), self.dt
        zb, vb, zw, vw, peak, stroke, squash = (np.zeros(n) for _ in range(7))
        for i in range(round(1.5 / dt)):  # 1.5 s, semi-implicit Euler from rest
            t = i * dt
            road = 0.5 * self.bump * (1 - np.cos(2 * np.pi * t / 0.25)) if t < 0.25 else 0.0
            spring = ks * (zw - zb) + cs * (vw - vb)
            ab = spring / self.mb
            vb += ab * dt
            vw += (self.kt * (road - zw) - spring) / self.mw * dt
            zb += vb * dt
            zw += vw * dt
            peak, stroke = np.maximum(peak, np.abs(ab)), np.maximum(stroke, np.abs(zb - zw))
            squash = np.maximum(squash, zw - road)  # the tyre's stretch past its static load
        load = (self.mb + self.mw) * 9.81 / self.kt  # static tyre deflection [m]
        g = np.column_stack([stroke - self.travel, squash / load - 1.0])
        return SimpleNamespace(objective=peak, constraints=g)
