"""The designs and figures printed in the seed paper (Tables 2 and 3)."""

import numpy as np

# Table 2, active designs (k1, c1, k3, c3, cr, k4, c4, cf) and peak |q1''| per profile
TABLE2 = {
    "run1": ([8756, 484, 123979, 875, 140101, 57264, 875, 106744], (0.3850, 0.3786)),
    "run2": ([8756, 484, 117307, 875, 133847, 55040, 875, 106744], (0.3738, 0.3714)),
    "run3": ([8756, 484, 88397, 1293, 98405, 57264, 875, 112999], (0.3748, 0.3829)),
    "run4": ([12510, 350, 68383, 875, 79641, 72831, 875, 140101], (0.3650, 0.3706)),
    "run5": ([12510, 350, 108412, 875, 123423, 63935, 875, 123423], (0.3662, 0.3705)),
}
# Table 3, passive designs (k1, c1, k3, c3, k4, c4)
TABLE3 = {
    "gradient_projection": ([8756, 1564, 35025, 6622, 35025, 8042], (3.19, 3.30)),
    "ga": ([63796, 751, 72831, 3169, 35025, 1918], (3.17, 3.12)),
}


def designs(table):
    names = list(table)
    X = np.array([table[n][0] for n in names], dtype=float)
    peaks = np.array([table[n][1] for n in names], dtype=float)
    return names, X, peaks
