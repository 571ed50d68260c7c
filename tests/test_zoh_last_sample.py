"""The sampled controller's torque samples and peak metrics against an independent zero-order hold
(docs/model.md §M11; issue 19, reproduction 7).

Every stored torque is the one the plant feels over the interval that its sample opens, and the
sample at the horizon's end ``T`` stores the torque of the last hold interval, the one it closes.
When the period divides the horizon, ``T`` is a hold boundary, and a command recomputed there acts
on nothing: no torque metric may count it.

The reference integrates the plant of ``tests/reference.py`` with scipy's DOP853, hold interval by
hold interval, the torque held constant over each: the command from the state at the interval's
start (``reference.torque``, clipped to the actuator limit). The gain at that state is the table's
(``GainTable.gain``) or the LQR's constant one; the torque law, the plant, the hold and the peaks
are computed here, independently of the kernel.
"""

from dataclasses import replace

import numpy as np
import pytest
import reference as ref
from scipy.integrate import solve_ivp

from sdre_cli.core.metrics import SATURATION_RTOL
from sdre_cli.study.simulate import GainTableController, LqrController, Scenario

HORIZON_S = 50.0

KERNEL_TOLERANCES = {"rtol": 1e-10, "atol_sigma": 1e-13, "atol_omega_rad_s": 1e-15}
"""The kernel's step control, tighter than the defaults, so its integration error (about 1e-10 in the
state) stays far below the comparison's tolerance."""

TORQUE_TOL_NM = 1e-9
"""Largest accepted difference of a stored torque or a peak (N m). Measured: at most 3e-11 N m over
these runs (the kernel at rtol 1e-10, the reference's DOP853 at rtol 1e-12), so 30 times the
integrators' disagreement, and eight orders of magnitude below the 0.8 N m by which the command
recomputed at ``T`` exceeds the felt peak with a 25 s period."""

LIMIT_NM = 0.25
"""An actuator limit (N m, every axis) that some held commands exceed and others do not."""


def _zoh_reference(gain, I, n, y0, period, times, limit):
    """The held commands and torques at the output ``times`` (s), and the command the law would
    compute at ``T`` from the final state.

    The sample at ``t`` gets the torque of the hold interval ``[t_k, t_(k+1))`` that contains it;
    the sample at ``T`` that of the last interval.
    """
    T = times[-1]
    starts = np.arange(0.0, T - 1e-9, period)
    y = np.asarray(y0, dtype=float)
    held_cmd, held_tau = [], []

    def command(y):
        s = ref.shadow(y[:3])
        return ref.torque(gain(np.r_[s, y[3:]]), s, y[3:], I, n)

    for a in starts:
        cmd = command(y)
        tau = np.clip(cmd, -limit, limit)
        held_cmd.append(cmd)
        held_tau.append(tau)

        def rhs(t, x, tau=tau):
            sd, wd = ref.plant(x[:3], x[3:], tau, I, n)
            return np.concatenate([sd, wd])

        y = solve_ivp(rhs, (a, min(a + period, T)), y, "DOP853", rtol=1e-12, atol=1e-14).y[:, -1]
    # The interval of each sample: the last start at or before it (T: the last interval).
    k = np.minimum(np.searchsorted(starts, times + 1e-9, side="right") - 1, len(starts) - 1)
    return np.array(held_cmd)[k], np.array(held_tau)[k], command(y)


def _runs(paper_cfg, paper_tables):
    case = paper_cfg.case("case1")  # the reproduction: its held loop diverges, the command grows
    table = paper_tables["case1"]
    K_lqr = LqrController(paper_cfg.inertia, case).gain
    return {
        "sdre-table": (GainTableController(table, paper_cfg.inertia, case), table.gain),
        "lqr": (LqrController(paper_cfg.inertia, case), lambda x: K_lqr),
    }


@pytest.mark.parametrize("limit", [None, LIMIT_NM], ids=["no-limit", "limit"])
@pytest.mark.parametrize(
    "controller, period",
    [("sdre-table", 25.0), ("sdre-table", 50.0), ("sdre-table", 20.0), ("lqr", 25.0), ("lqr", 20.0)],
)
def test_peak_torque_metrics_are_those_the_plant_felt(paper_cfg, paper_tables, controller, period, limit):
    """25 s and 50 s divide the 50 s horizon (its end is a hold boundary), 20 s does not."""
    ctl, gain = _runs(paper_cfg, paper_tables)[controller]
    sc = Scenario.from_config(paper_cfg)
    sc = replace(
        sc,
        simulation=replace(sc.simulation, horizon_s=HORIZON_S, **KERNEL_TOLERANCES),
        control_period_s=period,
        torque_limit_Nm=None if limit is None else np.full(3, limit),
    )
    res = ctl.simulate(sc, paper_cfg.inertia)
    assert res.status == "ok", res.reason
    assert res.t[-1] == HORIZON_S and len(res.t) == 51
    lim = np.inf if limit is None else limit
    y0 = np.concatenate([sc.sigma0, sc.omega0_rad_s])
    cmd, tau, cmd_at_T = _zoh_reference(gain, paper_cfg.inertia, sc.mean_motion_rad_s, y0, period, res.t, lim)

    # Every sample, t = T included, stores the torque the plant felt.
    assert np.abs(res.tau - tau).max() <= TORQUE_TOL_NM
    assert np.abs(res.tau_command - cmd).max() <= TORQUE_TOL_NM
    m = res.metrics
    assert m["max_torque_Nm"] == pytest.approx(np.abs(tau).max(), rel=0, abs=TORQUE_TOL_NM)
    assert m["max_torque_norm_Nm"] == pytest.approx(np.linalg.norm(tau, axis=1).max(), rel=0, abs=TORQUE_TOL_NM)
    assert m["max_command_torque_Nm"] == pytest.approx(np.abs(cmd).max(), rel=0, abs=TORQUE_TOL_NM)
    # No held command is within the tolerance of the limit, so the count of saturated samples is exact.
    assert (np.abs(np.abs(cmd) - lim) > 1e-6).all()
    saturated = (np.abs(tau) >= lim * (1.0 - SATURATION_RTOL)).any(axis=1)
    assert m["saturated_fraction"] == saturated.mean()
    if limit is not None and np.abs(cmd).max() > limit:
        assert 0.0 < m["saturated_fraction"] < 1.0  # the limit bites on some held intervals, not all

    if HORIZON_S % period == 0.0:
        # The test tells the conventions apart: the command the law would compute at T is far larger
        # than every torque the plant felt, and above the limit whenever nothing felt reached it.
        assert np.abs(cmd_at_T).max() > 1.5 * np.abs(cmd).max()
        assert np.abs(cmd_at_T).max() > LIMIT_NM
