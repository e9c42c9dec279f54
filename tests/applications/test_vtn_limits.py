"""The DSO's limits from its own network (`dso_feed.vtn.limits`): at each interval's import limit every bus is in
the band and a little more import leaves it, checked against pandapower's Newton-Raphson on the same net; the export
limit likewise at the upper edge; a feeder already out of the band gets an all-zero limit."""

from __future__ import annotations

import numpy as np

from benchmarks.reference import build_net, solve_newton_raphson
from dso_feed.vtn.limits import band_kept, site_limits
from simulator.physics.fleet import charger_buses
from simulator.physics.scenario_source import ScenarioSource

CHARGERS, TOL_KW = 150, 0.5


def forecast():
    source = ScenarioSource("34bus", chargers=CHARGERS, seed=3, steps=96)
    day = source.day(0)
    feeder = source.feeder
    p = (day.load_kw - day.pv_kw)[::8]  # every second hour: 12 intervals
    q = day.load_kvar[::8]
    p[:, 0] = q[:, 0] = 0.0
    return feeder, p, q, charger_buses(feeder, CHARGERS)


def test_at_each_import_limit_the_band_holds_and_a_little_more_breaks_it_also_for_pandapower():
    feeder, p, q, buses = forecast()
    limits = site_limits(feeder, p, q, buses, max_kw=20_000.0, tol_kw=TOL_KW)
    weights = np.bincount(buses, minlength=feeder.n_buses) / len(buses)
    inner = (limits.import_kw > 0) & (limits.import_kw < 20_000.0)
    assert inner.any(), limits.import_kw
    at = limits.import_kw
    assert band_kept(feeder, p, q, weights, at).all()
    assert not band_kept(feeder, p[inner], q[inner], weights, at[inner] + 2 * TOL_KW).any()
    net = build_net(feeder)
    reference = np.abs(solve_newton_raphson(net, p + at[:, None] * weights, q))[:, 1:]
    beyond = np.abs(solve_newton_raphson(net, p[inner] + (at[inner] + 2 * TOL_KW)[:, None] * weights, q[inner]))
    assert (reference.min(axis=1) >= 0.95 - 1e-6).all()  # the project's power flow and pandapower agree to 1e-6
    assert (beyond[:, 1:].min(axis=1) < 0.95 + 1e-6).all()


def test_the_export_limit_keeps_the_upper_edge_and_a_feeder_out_of_the_band_gets_zero():
    feeder, p, q, buses = forecast()
    limits = site_limits(feeder, p, q, buses, max_kw=20_000.0, tol_kw=TOL_KW)
    weights = np.bincount(buses, minlength=feeder.n_buses) / len(buses)
    assert band_kept(feeder, p, q, weights, -limits.export_kw).all() and (limits.export_kw > 0).all()
    overloaded = site_limits(feeder, p * 6.0, q * 6.0, buses, max_kw=20_000.0, tol_kw=TOL_KW)
    out = ~band_kept(feeder, p * 6.0, q * 6.0, weights, np.zeros(len(p)))  # below 0.95 p.u. before the site draws
    assert out.any() and (overloaded.import_kw[out] == 0.0).all()


def test_on_a_rated_grid_the_transformer_binds_the_import_limit_before_the_band():
    """SimBench 1-LV-semiurb4 at half, 0.8 and 1.5 times its peak load: the band alone would allow more import than
    the transformer carries; at the limit every branch is within its rating (the branch loadings are checked against
    pandapower's res_line/res_trafo in tests/physics/test_grids.py) and 1 kW more breaks one; at 1.5 times the
    transformer is over its rating before the site draws, so the limit is all-zero."""
    from simulator.physics import branches, grids, power_flow

    feeder = grids.load("simbench:1-LV-semiurb4--0-sw").feeder
    p = np.stack([feeder.pd_kw * k for k in (0.5, 0.8, 1.5)])
    q = np.stack([feeder.qd_kvar * k for k in (0.5, 0.8, 1.5)])
    buses = charger_buses(feeder, 41)
    weights = np.bincount(buses, minlength=feeder.n_buses) / len(buses)
    limits = site_limits(feeder, p, q, buses, max_kw=2_000.0, tol_kw=TOL_KW)
    voltage_only = site_limits(feeder, p, q, buses, max_kw=2_000.0, tol_kw=TOL_KW, loading_pct=np.inf)
    inner = slice(0, 2)
    assert (limits.import_kw[inner] < voltage_only.import_kw[inner] - 10.0).all(), (limits, voltage_only)

    def worst(site_kw):
        result = power_flow.solve(feeder, p + site_kw[:, None] * weights, q)
        return branches.branch_flows(feeder, result.v_pu).loading_percent.numpy().max(axis=1)

    assert (worst(limits.import_kw)[inner] <= 100.0).all()
    assert (worst(limits.import_kw + 2 * TOL_KW)[inner] > 100.0).all()
    assert worst(np.zeros(3))[2] > 100.0 and limits.import_kw[2] == 0.0
