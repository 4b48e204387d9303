"""The seed paper's suspension design problem (active or passive half-car)."""

from __future__ import annotations

import math

import numpy as np

from ..model import analyse_batch_on, params, road_table
from ..model.kernels import LANES, LOCAL_PEAKS, NCHAN, analyse_batch_local_on
from .base import Evaluation, check_designs, is_integer, is_real

VARIANTS = ("active", "passive")
PEAKS = ("profiles", "local")  # what ``peaks`` holds (the class docstring)
MAX_STEPS = 10**6  # RK4 steps of a horizon (the paper: 2000)
MAX_REPEAT = 10**6  # the cost knob: analyses of each design


def profile_maxima(peaks, kind: str = "profiles") -> np.ndarray:
    """Each road profile's peak |q1''| from a design's logged ``peaks`` of the layout
    ``kind`` (``SuspensionProblem``'s ``peaks`` argument)."""
    p = np.asarray(peaks, np.float64)
    return p.reshape(len(params.LAMBDAS), -1)[:, 0] if kind == "local" else p


def steps_of(t_end: float, dt: float) -> int:
    """The RK4 steps of a horizon ``t_end`` in steps ``dt`` (both > 0), or ``ValueError``:
    at most ``MAX_STEPS`` of them (the road tables hold every step), a whole number."""
    ratio = t_end / dt
    if not ratio <= MAX_STEPS + 0.5:
        raise ValueError(
            f"{ratio:.6g} steps is out of range; allowed: at most {MAX_STEPS} steps "
            f"(t_end {t_end}, dt {dt}; the road tables hold every step)"
        )
    n = round(ratio)
    if n < 1 or abs(n * dt - t_end) > 1e-9 * t_end:
        raise ValueError(f"t_end {t_end} is not a whole number of steps dt = {dt}")
    return n


CONSTRAINT_NAMES = (
    "g1_acc",
    "g2_front_tyre",
    "g3_rear_tyre",
    "g4_seat",
    "g5_rear_space",
    "g6_front_space",
)
_LIMITS = np.array(
    [
        params.ACC_LIMIT,
        params.TYRE_LIMIT,
        params.TYRE_LIMIT,
        params.SEAT_LIMIT,
        params.SPACE_LIMIT,
        params.SPACE_LIMIT,
    ]
)


class SuspensionProblem:
    """Minimise the peak seat acceleration over both road profiles (docs/model.md).

    Parameters
    ----------
    variant : ``"active"`` (8 variables, with skyhook gains cr, cf) or
        ``"passive"`` (6 variables, cr = cf = 0)
    dt : RK4 step [s] (the paper: 0.0025)
    t_end : horizon T [s] (the paper: 5)
    repeat : analyse each design this many times (a cost knob for scaling
        studies; the result is the same)
    bounds : optional ``{name: (lower, upper)}`` overriding Table 1
    peaks : ``"profiles"``: ``peaks`` (n, 2) holds the peak |q1''| of each profile;
        ``"local"``: (n, 6) the three largest local maxima in time of |q1''| on each
        profile (profile 0's first, largest first). The objective is the largest of
        them either way; ``local`` lets the continuous refinement see every smooth
        piece of that maximum, not only the profiles'.

    ``evaluate(X)`` returns ``objective`` f [m/s^2], ``constraints`` g1..g6
    (g1 in m/s^2, the rest in m), ``peaks`` and ``diverged``.
    """

    n_constraints = 6
    n_peaks = 2
    constraint_names = CONSTRAINT_NAMES
    lanes = LANES  # the kernel analyses designs in blocks of this many

    def __init__(
        self,
        variant: str = "active",
        dt: float = params.DT,
        t_end: float = params.T_END,
        repeat: int = 1,
        bounds: dict[str, tuple[float, float]] | None = None,
        peaks: str = "profiles",
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}; got {variant!r}")
        if peaks not in PEAKS:
            raise ValueError(f"peaks must be one of {', '.join(PEAKS)}; got {peaks!r}")
        self.local = peaks == "local"
        self.n_peaks = len(params.LAMBDAS) * (LOCAL_PEAKS if self.local else 1)
        if not (is_real(dt) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds; got {dt!r}")
        if not (is_real(t_end) and math.isfinite(t_end) and t_end > 0):
            raise ValueError(f"t_end must be a positive number of seconds; got {t_end!r}")
        dt, t_end = float(dt), float(t_end)
        n_steps = steps_of(t_end, dt)
        if not (is_integer(repeat) and 1 <= repeat <= MAX_REPEAT):
            raise ValueError(f"repeat must be an integer in 1..{MAX_REPEAT}; got {repeat!r}")
        repeat = int(repeat)
        self.variant = variant
        self.dt = float(dt)
        self.t_end = float(t_end)
        self.n_steps = int(n_steps)
        self.repeat = repeat
        self.names = params.ACTIVE_NAMES if variant == "active" else params.PASSIVE_NAMES
        table = dict(params.TABLE1_BOUNDS)
        for name, lu in (bounds or {}).items():
            if name not in self.names:
                raise ValueError(
                    f"bounds: unknown variable {name!r}; allowed: {', '.join(self.names)}"
                )
            if len(lu) != 2 or not all(is_real(v) for v in lu):
                raise ValueError(f"bounds.{name}: need (lower, upper), two numbers; got {lu!r}")
            lo, hi = float(lu[0]), float(lu[1])
            if not (0 <= lo < hi and math.isfinite(hi)):
                raise ValueError(
                    f"bounds.{name}: need 0 <= lower < upper, finite; got ({lo}, {hi})"
                )
            table[name] = (lo, hi)
        self.lower = np.array([table[n][0] for n in self.names])
        self.upper = np.array([table[n][1] for n in self.names])
        self._roads = road_table(np.array(params.LAMBDAS), self.dt, self.n_steps)

    @property
    def n_var(self) -> int:
        return len(self.names)

    def describe(self) -> dict:
        """Plain-data description, stored in run logs."""
        out = {
            "problem": "suspension",
            "variant": self.variant,
            "dt": self.dt,
            "t_end": self.t_end,
            "repeat": self.repeat,
        }
        custom = {
            n: [float(lo), float(hi)]
            for n, lo, hi in zip(self.names, self.lower, self.upper)
            if (lo, hi) != tuple(params.TABLE1_BOUNDS[n])
        }
        if custom:  # make_problem(describe()) gives this problem back
            out["bounds"] = custom
        if self.local:
            out["peaks"] = "local"
        return out

    def full_designs(self, X: np.ndarray) -> np.ndarray:
        """(n, 8) kernel designs ``(k1, c1, k3, c3, cr, k4, c4, cf)`` from (n, n_var)."""
        if self.variant == "active":
            return X
        full = np.zeros((X.shape[0], 8))
        full[:, [0, 1, 2, 3, 5, 6]] = X
        return full

    def evaluate(self, X: np.ndarray) -> Evaluation:
        X = check_designs(X, self.names)
        chans, tops, ok = self._analyse(self.full_designs(X), self._roads)
        return self._evaluation(chans, ok, tops)

    def _analyse(self, full: np.ndarray, roads: tuple) -> tuple:
        """The kernel's (channel maxima, local maxima or None, ok) on ``roads``, run
        ``repeat`` times."""
        for _ in range(self.repeat):
            if self.local:
                chans, tops, ok = analyse_batch_local_on(full, *roads, self.dt)
            else:
                (chans, ok), tops = analyse_batch_on(full, *roads, self.dt), None
        return chans, tops, ok

    # -- the analysis in parts: one road profile each (finer work for load balance) --
    @property
    def n_parts(self) -> int:
        """Independent parts of one analysis: the road profiles."""
        return len(self._roads[3])

    def evaluate_part(self, X: np.ndarray, part: int) -> np.ndarray:
        """Road profile ``part`` of ``evaluate(X)``: (n, 6) channel maxima (then its local
        maxima, with ``peaks = "local"``), then 1.0 where the integration stayed finite.
        ``combine`` of every part is ``evaluate``, bitwise."""
        if not (isinstance(part, (int, np.integer)) and 0 <= part < self.n_parts):
            raise ValueError(f"part must be an integer in 0..{self.n_parts - 1}; got {part!r}")
        X = check_designs(X, self.names)
        one = tuple(a[part : part + 1] for a in self._roads)
        chans, tops, ok = self._analyse(self.full_designs(X), one)
        cols = [] if tops is None else [tops[:, 0, :]]
        return np.column_stack([chans[:, 0, :], *cols, ok.astype(np.float64)])

    def combine(self, parts: list[np.ndarray]) -> Evaluation:
        """The ``Evaluation`` of ``evaluate_part``'s results for parts 0, 1, ..."""
        chans = np.stack([p[:, :NCHAN] for p in parts], axis=1)
        tops = np.stack([p[:, NCHAN:-1] for p in parts], axis=1) if self.local else None
        ok = np.logical_and.reduce([p[:, -1] != 0.0 for p in parts])
        return self._evaluation(chans, ok, tops)

    def _evaluation(self, chans: np.ndarray, ok: np.ndarray, tops=None) -> Evaluation:
        worst = chans.max(axis=1)  # (n, 6) maxima over the profiles
        constraints = worst - _LIMITS
        objective = worst[:, 0].copy()
        peaks = chans[:, :, 0].copy() if tops is None else tops.reshape(len(chans), -1)
        diverged = ~ok
        objective[diverged] = np.inf
        constraints[diverged] = np.inf
        peaks[diverged] = np.inf
        return Evaluation(objective, constraints, peaks, diverged)
