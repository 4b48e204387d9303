"""The half-car analysis against the paper, an independent ODE solution and the reference RK4."""

import numpy as np
import pytest
from paper import TABLE2, TABLE3, designs
from scipy.integrate import solve_ivp

from distga.model import analyse_batch, params, reference_peaks, reference_response, system_matrix
from distga.model.kernels import analyse_batch_local_on, analyse_batch_on
from distga.problems import SuspensionProblem

WL = np.array(params.LAMBDAS)


@pytest.mark.parametrize("variant,table", [("active", TABLE2), ("passive", TABLE3)])
def test_published_designs_reproduce_printed_peaks(variant, table):
    names, X, printed = designs(table)
    e = SuspensionProblem(variant).evaluate(X)
    rel = np.abs(e.peaks - printed) / printed
    assert rel.max() < 0.01, dict(zip(names, rel.max(axis=1)))
    assert not e.diverged.any()


def test_table3_ga_design_feasible_and_gradient_projection_on_tyre_boundary():
    _, X, _ = designs(TABLE3)
    e = SuspensionProblem("passive").evaluate(X)
    gp, ga = 0, 1
    assert e.feasible[ga]
    assert abs(e.constraints[gp, 1]) < 0.002 and abs(e.constraints[gp, 2]) < 0.002


def test_published_active_designs_are_feasible_or_on_the_boundary():
    _, X, _ = designs(TABLE2)
    e = SuspensionProblem("active").evaluate(X)
    assert (e.constraints.max(axis=1) < 0.002).all()


def _exact_samples(x, wavelength, dt, n_steps):
    """High-accuracy solution at t_n, integrated piecewise between the input's kinks."""
    a = system_matrix(np.asarray(x, float))
    tau = params.TAU
    end = 2 * wavelength / params.V

    def rhs(t, y):
        dy = a @ y
        for row, shift in ((7, tau), (8, 0.0)):
            s = t - shift
            if 0.0 <= s <= end:
                w = 2 * np.pi * params.V / wavelength
                q = 0.5 * params.H * (np.cos(w * s) - 1)
                qd = -0.5 * params.H * w * np.sin(w * s)
                dy[row] += (params.KT * q + params.CT * qd) / params.MT
        return dy

    t_grid = np.arange(n_steps + 1) * dt
    knots = sorted({0.0, tau, end, tau + end, t_grid[-1]})
    knots = [k for k in knots if k <= t_grid[-1]]
    y0 = np.zeros(10)
    out = np.zeros((n_steps + 1, 10))
    for lo, hi in zip(knots[:-1], knots[1:]):
        sel = (t_grid >= lo) & (t_grid <= hi)
        sol = solve_ivp(
            rhs,
            (lo, hi),
            y0,
            method="DOP853",
            rtol=1e-12,
            atol=1e-14,
            t_eval=t_grid[sel],
            dense_output=False,
        )
        out[sel] = sol.y.T
        y0 = solve_ivp(rhs, (lo, hi), y0, method="DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
    return t_grid, out


def _acc(x, y):
    a = system_matrix(np.asarray(x, float))
    return y @ a[5]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["run5", "run1"])
def test_peaks_agree_with_independent_solution(name):
    x = np.array(TABLE2[name][0], float)
    for wl in WL:
        t, y = _exact_samples(x, wl, params.DT, 2000)
        exact_peak = np.abs(_acc(x, y)).max()
        rk4_peak = reference_peaks(x, wl, params.DT, 2000)[0]
        assert abs(rk4_peak - exact_peak) / exact_peak < 1e-3


@pytest.mark.slow
def test_rk4_state_error_falls_by_about_16_when_dt_halves():
    x = np.array(TABLE2["run5"][0], float)
    wl = WL[1]
    instants = (0.1, 0.5, 1.0)  # seconds, on both grids
    errors = []
    for dt in (0.005, 0.0025, 0.00125):
        n = round(params.T_END / dt)
        _, ys, _, _ = reference_response(x, wl, dt, n)
        t, exact = _exact_samples(x, wl, dt, n)
        idx = [round(s / dt) for s in instants]
        errors.append(np.abs(ys[idx] - exact[idx]).max())
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    assert all(10 < r < 24 for r in ratios), (errors, ratios)


def _random_designs(rng, n, variant):
    p = SuspensionProblem(variant)
    X = p.lower + (p.upper - p.lower) * rng.random((n, p.n_var))
    return p, p.full_designs(X)


@pytest.mark.parametrize("variant", ["active", "passive"])
def test_fast_kernel_equals_reference_kernel(variant):
    rng = np.random.default_rng(7)
    _, full = _random_designs(rng, 200, variant)
    fast, ok = analyse_batch(full, WL, params.DT, 2000)
    assert ok.all()
    ref = np.array([[reference_peaks(x, wl, params.DT, 2000) for wl in WL] for x in full])
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=0)


def test_passive_equals_active_with_zero_skyhook():
    rng = np.random.default_rng(3)
    pp = SuspensionProblem("passive")
    Xp = pp.lower + (pp.upper - pp.lower) * rng.random((20, 6))
    Xa = np.insert(np.insert(Xp, 4, 0.0, axis=1), 7, 0.0, axis=1)
    ep = pp.evaluate(Xp)
    ea = SuspensionProblem("active").evaluate(Xa)
    assert np.array_equal(ep.objective, ea.objective)
    assert np.array_equal(ep.constraints, ea.constraints)


def test_result_is_bitwise_independent_of_batch_and_position():
    rng = np.random.default_rng(11)
    _, full = _random_designs(rng, 37, "active")
    batch, _ = analyse_batch(full, WL, params.DT, 2000)
    for i in (0, 5, 8, 36):
        alone, _ = analyse_batch(full[i : i + 1], WL, params.DT, 2000)
        assert np.array_equal(alone[0], batch[i])
    perm = rng.permutation(37)
    shuffled, _ = analyse_batch(full[perm], WL, params.DT, 2000)
    assert np.array_equal(shuffled, batch[perm])


@pytest.mark.parametrize("variant", ["active", "passive"])
def test_narrow_tail_blocks_equal_wide_blocks_bitwise(variant):
    # 1-4 designs run in the 4-lane block, 5-8 in the 8-lane one; batches of 9-12 end
    # with a narrow tail: every design must come out the same as in a wide block
    rng = np.random.default_rng(11)
    _, full = _random_designs(rng, 24, variant)
    ref, ok_ref = analyse_batch(full, WL, params.DT, 2000)
    for n in range(1, 13):
        for start in (0, 24 - n):
            got, ok = analyse_batch(full[start : start + n], WL, params.DT, 2000)
            assert np.array_equal(got, ref[start : start + n]), (n, start)
            assert np.array_equal(ok, ok_ref[start : start + n])


def test_diverging_design_is_flagged_not_nan():
    p = SuspensionProblem("active", bounds=None)
    X = np.array([TABLE2["run5"][0], TABLE2["run5"][0]], float)
    X[1, 0] = 1e9  # seat spring far outside Table 1: RK4 at dt = 2.5 ms is unstable
    e = p.evaluate(X)
    assert e.diverged.tolist() == [False, True]
    assert np.isinf(e.objective[1]) and np.isinf(e.constraints[1]).all()
    assert not np.isnan(e.objective).any() and not np.isnan(e.constraints).any()
    assert not e.feasible[1]


def test_longer_step_diverges_cleanly():
    p = SuspensionProblem("active", dt=0.02, t_end=5.0)
    e = p.evaluate(np.array([TABLE2["run5"][0]], float))
    assert e.diverged[0] and np.isinf(e.objective[0])


@pytest.mark.parametrize(
    "X,match",
    [
        (np.zeros((3, 7)), "shape"),
        (np.zeros(8), "shape"),
        (np.array([[1.0, np.nan, 1, 1, 1, 1, 1, 1]]), "'c1'.*NaN"),
        (np.array([[1.0, 1, 1, 1, np.inf, 1, 1, 1]]), "'cr'.*infinity"),
        (np.array([[1.0, 1, 1, 1, 1, -5.0, 1, 1]]), "'k4'.*negative"),
    ],
)
def test_bad_designs_raise_value_error_naming_the_column(X, match):
    with pytest.raises(ValueError, match=match):
        SuspensionProblem("active").evaluate(X)


def test_problem_api_names_and_bounds():
    a = SuspensionProblem(variant="active")
    assert a.names == ("k1", "c1", "k3", "c3", "cr", "k4", "c4", "cf") and a.n_var == 8
    assert a.lower[4] == 8756 and a.upper[4] == 140101
    p = SuspensionProblem(variant="passive")
    assert p.names == ("k1", "c1", "k3", "c3", "k4", "c4") and p.n_var == 6
    with pytest.raises(ValueError, match="variant"):
        SuspensionProblem(variant="semi")


def test_problem_arguments_and_the_description_round_trip():
    from distga.problems import AnalyticProblem, make_problem

    q = SuspensionProblem(bounds={"k1": (1000.0, 2000.0)}, repeat=np.int64(2))
    back = make_problem(q.describe())  # the run log's ``problem`` attribute
    assert np.array_equal(back.lower, q.lower) and np.array_equal(back.upper, q.upper)
    assert back.repeat == 2 and "bounds" not in SuspensionProblem().describe()
    assert AnalyticProblem(np.int64(3)).n_var == 3
    for bad in ({"dt": True}, {"repeat": True}, {"bounds": {"k1": (1, 2, 3)}}):
        with pytest.raises(ValueError):
            SuspensionProblem(**bad)
    with pytest.raises(ValueError, match="n_var"):
        AnalyticProblem(True)


def test_committed_block_module_is_what_the_generator_writes():
    from distga.model import _codegen

    assert _codegen.target().read_text() == _codegen.source()


def _local_maxima(acc, k=3):
    """The ``k`` largest local maxima of |acc| over the samples after t = 0 (the
    kernel's rule: higher than the sample before, not lower than the one after; the
    last sample counts where it rose to it), largest first, 0 where fewer."""
    v = np.concatenate([[0.0], np.abs(acc[1:]), [0.0]])
    top = sorted((v[t] for t in range(1, len(v) - 1) if v[t - 1] < v[t] >= v[t + 1]), reverse=True)
    return np.array((top + [0.0] * k)[:k])


@pytest.mark.parametrize("variant", ["active", "passive"])
def test_local_peaks_are_the_largest_local_maxima_of_the_seat_acceleration(variant):
    rng = np.random.default_rng(17)
    p, full = _random_designs(rng, 13, variant)  # a wide block and a narrow tail
    chans, tops, ok = analyse_batch_local_on(full, *p._roads, p.dt)
    plain, ok_plain = analyse_batch_on(full, *p._roads, p.dt)
    assert np.array_equal(chans, plain) and np.array_equal(ok, ok_plain)
    assert np.array_equal(tops[:, :, 0], chans[:, :, 0])  # the largest is the maximum
    assert (tops[:, :, 0] > tops[:, :, 1]).any() and (tops[:, :, 1] >= tops[:, :, 2]).all()
    for i in (0, 8, 12):
        for j, wl in enumerate(WL):
            _, _, acc, _ = reference_response(full[i], wl, p.dt, p.n_steps)
            np.testing.assert_allclose(tops[i, j], _local_maxima(acc), rtol=1e-9, atol=0)
    for n in (1, 5, 9):  # a design's local maxima do not depend on its block
        _, alone, _ = analyse_batch_local_on(full[-n:], *p._roads, p.dt)
        assert np.array_equal(alone, tops[-n:])


def test_the_local_peaks_problem_keeps_the_objective_and_constraints():
    rng = np.random.default_rng(2)
    plain = SuspensionProblem("passive")
    local = SuspensionProblem("passive", peaks="local")
    X = plain.lower + (plain.upper - plain.lower) * rng.random((11, 6))
    X[3, 0] = 1e9  # diverges
    a, b = plain.evaluate(X), local.evaluate(X)
    assert plain.n_peaks == 2 and local.n_peaks == 6 and b.peaks.shape == (11, 6)
    for k in ("objective", "constraints", "diverged"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert np.array_equal(b.peaks[:, [0, 3]], a.peaks)  # each profile's largest first
    ok = ~b.diverged
    assert np.array_equal(b.peaks[ok].max(axis=1), b.objective[ok]) and np.isinf(b.peaks[3]).all()
    parts = [local.evaluate_part(X, k) for k in range(local.n_parts)]
    assert parts[0].shape == (11, 10)
    got = local.combine(parts)
    for k in ("objective", "constraints", "peaks", "diverged"):
        assert np.array_equal(getattr(got, k), getattr(b, k)), k
    from distga.problems import make_problem

    back = make_problem(local.describe())
    assert back.n_peaks == 6 and "peaks" not in plain.describe()
    with pytest.raises(ValueError, match="peaks must be one of profiles, local"):
        SuspensionProblem(peaks="all")


@pytest.mark.parametrize("variant", ["active", "passive"])
def test_the_parts_of_an_analysis_combine_to_it_bitwise(variant):
    p = SuspensionProblem(variant, repeat=2)
    rng = np.random.default_rng(5)
    X = p.lower + (p.upper - p.lower) * rng.random((13, p.n_var))
    X[4, 0] = 1e9  # a diverging design too
    whole = p.evaluate(X)
    parts = [p.evaluate_part(X, k) for k in range(p.n_parts)]
    assert p.n_parts == 2 and parts[0].shape == (13, 7)
    got = p.combine(parts)
    for k in ("objective", "constraints", "peaks", "diverged"):
        assert np.array_equal(getattr(got, k), getattr(whole, k)), k
    assert whole.diverged[4] and got.diverged[4]
    with pytest.raises(ValueError, match="part"):
        p.evaluate_part(X, 2)
