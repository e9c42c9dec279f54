"""pandapower Newton-Raphson as the reference solver for the project's own power flow, shared by the tests
(`tests/physics/test_power_flow.py`) and `benchmarks.power_flow`; it lives in the installed `benchmarks` package so that
the benchmark runs from any folder."""

from __future__ import annotations

import warnings

import numpy as np

from simulator.physics.feeders import Feeder

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import pandapower as pp


def build_net(feeder: Feeder) -> pp.pandapowerNet:
    """The feeder as a pandapower network: lines of 1 km with the table's total R/X, loads at their buses."""
    net = pp.create_empty_network(sn_mva=feeder.s_base_kva / 1000.0)
    for bus in feeder.bus_ids:
        pp.create_bus(net, vn_kv=feeder.v_base_kv, name=str(bus))
    pp.create_ext_grid(net, bus=0, vm_pu=1.0, va_degree=0.0)
    for a, b, r, x in zip(feeder.line_from, feeder.line_to, feeder.r_ohm, feeder.x_ohm, strict=True):
        pp.create_line_from_parameters(
            net,
            int(a),
            int(b),
            length_km=1.0,
            r_ohm_per_km=float(r),
            x_ohm_per_km=float(x),
            c_nf_per_km=0.0,
            max_i_ka=1e3,
        )
    for bus in range(1, feeder.n_buses):
        pp.create_load(net, bus, p_mw=0.0, q_mvar=0.0)
    return net


def grid_net(name: str) -> pp.pandapowerNet:
    """An imported grid's own pandapower net (`simulator.physics.grids`), its loads, generators and storage zeroed
    and one load per feeder bus (at the bus that represents it) in their place: the same net, driven by bus powers
    like `build_net`'s (solve it with ``buses=feeder.bus_ids, init="auto"``)."""
    import copy

    from simulator.physics import grids

    grid = grids.load(name)
    net = copy.deepcopy(grid.net)
    for kind in ("load", "sgen", "storage"):
        net[kind]["p_mw"] = 0.0
        net[kind]["q_mvar"] = 0.0
    net.load.drop(net.load.index, inplace=True)
    for bus in grid.feeder.bus_ids[1:]:
        pp.create_load(net, int(bus), p_mw=0.0, q_mvar=0.0)
    return net


def solve_newton_raphson(
    net: pp.pandapowerNet,
    p_kw: np.ndarray,
    q_kvar: np.ndarray,
    *,
    buses: np.ndarray | None = None,
    init: str = "flat",
) -> np.ndarray:
    """Complex voltages [batch, n_buses] from pandapower NR, one scenario at a time, at ``buses`` (pandapower bus
    indices in feeder order; default every bus of the net). On a `grid_net`, pass the feeder's ``bus_ids`` and
    ``init="auto"``: a flat start does not converge across a transformer's 150-degree phase shift, and the angles
    below it include that shift, which the project's power flow drops."""
    out = np.empty(p_kw.shape, dtype=np.complex128)
    buses = net.bus.index.to_numpy() if buses is None else buses
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for row in range(p_kw.shape[0]):
            net.load["p_mw"] = p_kw[row, 1:] / 1000.0
            net.load["q_mvar"] = q_kvar[row, 1:] / 1000.0
            pp.runpp(net, algorithm="nr", tolerance_mva=1e-10, max_iteration=50, init=init, numba=True)
            vm = net.res_bus.loc[buses, "vm_pu"].to_numpy()
            va = np.deg2rad(net.res_bus.loc[buses, "va_degree"].to_numpy())
            out[row] = vm * np.exp(1j * va)
    return out
