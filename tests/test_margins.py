"""The linear analysis (docs/model.md §M14) against an independent linearisation.

The reference here is the closed loop written again in numpy from docs/model.md (``reference.py``'s
plant, feedforward and gravity gradient; the table's gains through scipy's
``RegularGridInterpolator``, the LQR and the exact SDRE gains from ``scipy.linalg.solve_continuous_are``),
its equilibrium found by Newton's method on all six states with a finite-difference Jacobian, and
its linearisation by central differences (steps ``h`` and ``h/2``, extrapolated) of that
right-hand side. python-control then gets those matrices (``control.c2d`` for the hold) on the
module's frequency grid. The poles must agree to 1e-6 relative and the disk margin to 1e-4.
"""

import dataclasses
import math
import warnings

import control
import numpy as np
import pytest
import reference as ref
from scipy.interpolate import RegularGridInterpolator
from scipy.linalg import solve_continuous_are
from test_lazy_imports import loaded_after

from sdre_cli.core.linear import pole_figures
from sdre_cli.study.margins import (
    COARSE_STRIDE,
    GRID_POINTS,
    _grid_margins,
    disk_margins_of,
    frequency_grid,
    linearise_run,
    loop_margins,
)
from sdre_cli.study.simulate import Scenario, make_controller

# A spacecraft inside the paper's 20 % set: moments scaled, axes turned by a few degrees.
_TURN = np.array([[0.9986, -0.0436, 0.0300], [0.0423, 0.9982, 0.0424], [-0.0318, -0.0411, 0.9986]])
_U, _, _VT = np.linalg.svd(_TURN)
TURN = _U @ _VT  # the nearest rotation


def perturbed_inertia(I):
    J, V = np.linalg.eigh(I)
    W = TURN @ V
    It = W @ np.diag(J * np.array([1.15, 0.88, 1.07])) @ W.T
    return 0.5 * (It + It.T)


@pytest.fixture(scope="module")
def case2_table(paper_cfg):
    from sdre_cli.study.tables import build_case_table

    return build_case_table(paper_cfg, paper_cfg.case("case2"))


def _care_gain(sigma, omega, I, case):
    """K = R^-1 B' P of the CARE at A(x) (paper eq. 22 written from docs/model.md §M3, §M5)."""
    A = np.zeros((6, 6))
    A[:3, 3:] = ref.G(sigma)
    A[3:, 3:] = -np.linalg.solve(I, ref.S(omega) @ I)
    B = np.vstack([np.zeros((3, 3)), np.linalg.inv(I)])
    Q = np.diag([case.q1] * 3 + [case.q2] * 3)
    R = case.r * np.eye(3)
    return np.linalg.solve(R, B.T @ solve_continuous_are(A, B, Q, R))


class ReferenceLoop:
    """The closed loop in numpy: ``tau = -K(x) x + feedforward`` (nominal I) on the truth plant (I_t)."""

    def __init__(self, kind, cfg, case, I_t, gravity_gradient, table=None):
        self.I, self.I_t, self.n, self.gg = cfg.inertia, I_t, cfg.mean_motion_rad_s, gravity_gradient
        self.kind, self.case = kind, case
        if kind == "sdre-table":
            self.bp = table.breakpoints
            self.interp = RegularGridInterpolator(table.breakpoints, table.gains.reshape(*table.shape, 18))
        if kind == "lqr":
            self.K0 = _care_gain(np.zeros(3), np.zeros(3), self.I, case)

    def gain(self, x):
        if self.kind == "sdre-table":
            return self.interp(x[None, :])[0].reshape(3, 6)
        if self.kind == "lqr":
            return self.K0
        return _care_gain(x[:3], x[3:], self.I, self.case)

    def torque(self, x):
        return -self.gain(x) @ x + ref.feedforward(x[:3], x[3:], self.I, self.n)

    def plant(self, x, tau):
        dist = ref.gravity_gradient(x[:3], self.I_t, self.n) if self.gg else np.zeros(3)
        sd, wd = ref.plant(x[:3], x[3:], tau, self.I_t, self.n, dist)
        return np.concatenate([sd, wd])

    def rhs(self, x):
        return self.plant(x, self.torque(x))

    def steps(self, x):
        """Difference steps and which coordinates straddle a kink: 1e-6, or a quarter of the distance to
        a breakpoint of the table's grid (a kink of the interpolation) when that is closer; a coordinate
        on a breakpoint (within 1e-9) straddles it, and the central difference then gives the mean of
        the two slopes."""
        h = np.full(6, 1e-6)
        kink = np.zeros(6, dtype=bool)
        if self.kind == "sdre-table":
            for k in range(6):
                d = float(np.min(np.abs(self.bp[k] - x[k])))
                if 1e-9 < d < 4e-6:
                    h[k] = d / 4
                kink[k] = d <= 1e-9
        return h, kink


def jacobian(fun, x, steps):
    """Central differences of steps h and h/2, extrapolated: for an error in h^2 (a smooth function),
    or, across a kink (piecewise quadratic: an error in h), for an error in h."""
    h, kink = steps
    cols = []
    for k in range(len(x)):
        e = np.zeros(len(x))
        e[k] = h[k]
        d1 = (fun(x + e) - fun(x - e)) / (2 * h[k])
        d2 = (fun(x + e / 2) - fun(x - e / 2)) / h[k]
        cols.append(2 * d2 - d1 if kink[k] else (4 * d2 - d1) / 3)
    return np.column_stack(cols)


def reference_linearisation(loop):
    """Equilibrium by a 6-state Newton solve from the origin, then (A, B, K) by differences."""
    x = np.zeros(6)
    for _ in range(8):
        dx = np.linalg.solve(jacobian(loop.rhs, x, loop.steps(x)), -loop.rhs(x))
        x = x + dx
        if np.max(np.abs(dx)) <= 1e-10 * np.max(np.abs(x)):
            break
    tau = loop.torque(x)
    steps = loop.steps(x)
    A = jacobian(lambda p: loop.plant(p, tau), x, steps)
    B = jacobian(lambda t: loop.plant(x, t), tau, (np.full(3, 1e-3), np.zeros(3, dtype=bool)))
    K = -jacobian(loop.torque, x, steps)
    return x, A, B, K


def _match(p, q):
    """Largest relative distance from each pole of ``q`` to the nearest of ``p``."""
    return max(np.min(np.abs(p - z)) / abs(z) for z in q)


SCENARIOS = [
    # (controller, perturbed inertia, gravity gradient, control period s)
    ("sdre-table", False, False, None),
    ("sdre-table", True, True, None),
    ("sdre-table", True, True, 2.0),
    ("sdre-online", True, True, None),
]


@pytest.mark.parametrize(("kind", "perturbed", "gg", "period"), SCENARIOS)
def test_linearisation_and_margins_match_an_independent_reference(paper_cfg, case2_table, kind, perturbed, gg, period):
    case = paper_cfg.case("case2")
    I_t = perturbed_inertia(paper_cfg.inertia) if perturbed else paper_cfg.inertia
    scenario = dataclasses.replace(Scenario.from_config(paper_cfg), gravity_gradient=gg, control_period_s=period)
    controller = make_controller(kind, case2_table, paper_cfg.inertia, case)
    lin = linearise_run(controller, scenario, I_t)

    loop = ReferenceLoop(kind, paper_cfg, case, I_t, gg, case2_table)
    x_ref, A, B, K = reference_linearisation(loop)

    # The equilibrium: the origin exactly for the nominal plant without gravity gradient; otherwise a
    # fixed point of the reference right-hand side, a few thousandths of a degree away.
    if not perturbed and not gg:
        assert np.all(lin.x_eq == 0.0)
    else:
        angle = math.degrees(4 * math.atan(np.linalg.norm(lin.x_eq[:3])))
        assert 1e-4 < angle < 0.1, angle
        assert np.max(np.abs(loop.rhs(lin.x_eq))) <= 1e-12 * np.max(np.abs(loop.rhs(np.zeros(6))))
        assert np.max(np.abs(lin.x_eq - x_ref)) <= 1e-9 * np.max(np.abs(x_ref))
    assert np.all(lin.x_eq[3:] == 0.0)

    # The poles (z of the sampled loop with python-control's own zero-order hold).
    if period is None:
        p_ref = np.linalg.eigvals(A - B @ K)
        L_ref = control.ss(A, B, K, np.zeros((3, 3)))
    else:
        sd = control.c2d(control.ss(A, B, np.eye(6), np.zeros((6, 3))), period, method="zoh")
        p_ref = np.linalg.eigvals(sd.A - sd.B @ K)
        L_ref = control.ss(sd.A, sd.B, K, np.zeros((3, 3)), period)
    p = lin.poles()
    assert _match(p, p_ref) <= 1e-6 and _match(p_ref, p) <= 1e-6
    s_ref = p_ref if period is None else np.log(p_ref) / period
    slowest, damping = pole_figures(lin.continuous_poles())
    assert slowest == pytest.approx(np.max(-1 / s_ref.real), rel=1e-6)
    assert damping == pytest.approx(np.min(-s_ref.real / np.abs(s_ref)), rel=1e-6)

    # The disk margin: python-control on the reference matrices over the module's grid.
    grid = frequency_grid(lin)
    assert grid.size == GRID_POINTS
    mag = np.abs(s_ref)
    assert grid[0] == pytest.approx(10.0 ** (math.floor(math.log10(mag.min())) - 2))
    top = 10.0 ** (math.ceil(math.log10(mag.max())) + 2)
    assert grid[-1] == pytest.approx(top if period is None else min(top, math.pi / period))
    dm_ref = control.disk_margins(L_ref, grid, skew=0.0, returnall=True)[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # python-control's "above Nyquist frequency", among others
        dm, dgm, dpm, w = disk_margins_of(lin)
    assert abs(dm - dm_ref.min()) <= 1e-4
    assert dm <= dm_ref.min() + 1e-9  # the refinement only goes down
    assert grid[max(np.argmin(dm_ref) - 1, 0)] <= w <= grid[min(np.argmin(dm_ref) + 1, grid.size - 1)]
    # Balanced disk (skew 0): the gain interval [(1 - a/2)/(1 + a/2), its inverse] and its phase.
    g = (1 - dm / 2) / (1 + dm / 2)
    assert dgm == pytest.approx(-20 * math.log10(g), rel=1e-12)
    assert dpm == pytest.approx(math.degrees(math.acos((1 + g * (1 / g)) / (g + 1 / g))), rel=1e-12)
    assert 0.8 < dm < 2.0  # an LQR-like loop: about 11 dB and 58 deg


def test_an_unstable_hold_has_no_margin(paper_cfg):
    # Case 1 (r = 1) with a 40 s hold: the sampled loop is unstable, and the margins say so.
    case = paper_cfg.case("case1")
    scenario = dataclasses.replace(Scenario.from_config(paper_cfg), control_period_s=40.0)
    m = loop_margins(make_controller("lqr", None, paper_cfg.inertia, case), scenario, paper_cfg.inertia)
    assert m.slowest_time_constant_s == math.inf
    assert (m.disk_margin, m.disk_gain_margin_dB, m.disk_phase_margin_deg) == (0.0, 0.0, 0.0)


def test_sampled_grid_stays_below_nyquist(paper_cfg):
    # python-control refuses (warns) at omega T > pi; 10 ** log10(pi / T) can round above it.
    controller = make_controller("lqr", None, paper_cfg.inertia, paper_cfg.case("case1"))
    for period in np.linspace(0.5, 12.0, 24):
        scenario = dataclasses.replace(Scenario.from_config(paper_cfg), control_period_s=float(period))
        grid = frequency_grid(linearise_run(controller, scenario, paper_cfg.inertia))
        assert grid[-1] * period <= math.pi
        assert grid[-1] == pytest.approx(math.pi / period, rel=1e-9)


def test_nominal_margins_rows(paper_cfg, monkeypatch):
    # The rows' plumbing: one loop_margins per (case, controller), on the nominal inertia and the
    # config's scenario, repeated per level as run 0 (the numbers themselves are the test above's).
    import sdre_cli.study.margins as margins

    calls = []

    def fake(controller, scenario, true_inertia):
        calls.append((controller, scenario, true_inertia))
        k = len(calls)
        return margins.LoopMargins(10.0 * k, 0.7, 1.0 + k, 9.0 + k, 50.0 + k, 0.01, 0.0)

    monkeypatch.setattr(margins, "loop_margins", fake)
    controllers = {(c.name, "sdre-table"): f"controller of {c.name}" for c in paper_cfg.cases}
    rows = margins.nominal_margins(paper_cfg, controllers)
    assert [c[0] for c in calls] == [f"controller of case{i}" for i in (1, 2, 3, 4)]
    assert all(np.array_equal(c[2], paper_cfg.inertia) for c in calls)
    for _, scenario, _ in calls:
        assert scenario.mean_motion_rad_s == paper_cfg.mean_motion_rad_s
        assert scenario.gravity_gradient == paper_cfg.gravity_gradient
        assert scenario.hold_period_s == paper_cfg.simulation.control_period_s
    assert [(r["case"], r["controller"], r["level"], r["run"]) for r in rows] == [
        (f"case{i}", "sdre-table", lv, 0) for i in (1, 2, 3, 4) for lv in ("10pct", "20pct")
    ]
    assert [(r["disk_margin"], r["disk_gain_margin_dB"], r["disk_phase_margin_deg"]) for r in rows] == [
        (1.0 + k, 9.0 + k, 50.0 + k) for k in (1, 1, 2, 2, 3, 3, 4, 4)
    ]
    assert set(rows[0]) == {"case", "controller", "level", "run", *margins.MARGIN_COLUMNS}


def test_a_study_never_imports_python_control():
    loaded, _ = loaded_after("import sdre_cli.pipeline, sdre_cli.study.margins")
    assert not loaded["control"]


@pytest.mark.parametrize("span", [(-3.0, 2.0), (-3.0, -1.2), (-0.2, 2.0)])
def test_the_grid_search_finds_the_whole_grids_minimum(span):
    # Three decoupled loops k / (s (s + a)): one smooth minimum of the disk margin near crossover (about
    # 0.1-1 rad/s). Over the whole span, and over spans that end before it (the minimum at the last
    # point) or start after it (at the first): the points evaluated are python-control's on the whole
    # grid, and their least is the whole grid's least, found from far fewer evaluations.
    a, k, z = np.diag([0.3, 1.0, 2.0]), np.diag([0.2, 0.8, 3.0]), np.zeros((3, 3))
    L = control.ss(np.block([[-a, z], [np.eye(3), z]]), np.vstack([np.eye(3), z]), np.hstack([z, k]), z)
    omega = np.logspace(*span, GRID_POINTS)
    full = control.disk_margins(L, omega, skew=0.0, returnall=True)[0]
    dm = _grid_margins(L, omega)
    seen = ~np.isnan(dm)
    assert np.array_equal(dm[seen], full[seen])
    assert np.nanargmin(dm) == np.argmin(full)
    assert seen.sum() <= GRID_POINTS / COARSE_STRIDE + 3 * COARSE_STRIDE
