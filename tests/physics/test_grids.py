"""Imported pandapower grids against pandapower itself: voltages and loadings by Newton-Raphson on the same net,
gradients by finite differences, and every network the importer must refuse with the error it must print."""

import copy
import itertools
import warnings

import numpy as np
import pandapower as pp
import pytest
import simbench
import torch

from simulator.physics import branches, feeders, fleet, grids, power_flow, scenario, timeseries

LOW_VOLTAGE = ["1-LV-rural1", "1-LV-rural2", "1-LV-rural3", "1-LV-semiurb4", "1-LV-semiurb5", "1-LV-urban6"]
MEDIUM_VOLTAGE = ["1-MV-rural", "1-MV-semiurb", "1-MV-urban", "1-MV-comm"]
MESHED = [f"{grid}--{case}-no_sw" for grid in ("1-MV-urban", "1-MV-comm") for case in (0, 1, 2)]
"""Without its switches, the urban and commercial MV grids' rings are closed (the open switches are bus-bus ones)."""
EVERY_RADIAL = [f"{grid}--{case}-{switches}" for grid in LOW_VOLTAGE + MEDIUM_VOLTAGE for case in (0, 1, 2)
                for switches in ("sw", "no_sw") if f"{grid}--{case}-{switches}" not in MESHED]  # fmt: skip
"""Every radial SimBench grid of one voltage level, LV or MV: today's (0) and the two future scenarios with more
load, PV and batteries (1, 2), with and without their switches modelled (54 of the 60)."""
VOLTAGE_TOLERANCE_PU = 1e-6
"""The issue's bound where the transformer model is pandapower's (every term kept but the phase shift, which moves
no magnitude on a radial net); both solvers converge far below it (NR to 1e-10 MVA of mismatch)."""
EV_KW = 11.0


def reference(grid, load_p_kw, load_q_kvar, sgen_p_kw, storage_p_kw=None):
    """pandapower NR on a copy of the grid's net with the given element powers."""
    net = copy.deepcopy(grid.net)
    if grid.storage_ids.size:
        net.storage.loc[grid.storage_ids, "p_mw"] = (0.0 if storage_p_kw is None else storage_p_kw) / 1000.0
        net.storage["scaling"] = 1.0
    net.load.loc[grid.load_ids, "p_mw"] = load_p_kw / 1000.0
    net.load.loc[grid.load_ids, "q_mvar"] = load_q_kvar / 1000.0
    net.load["scaling"] = 1.0
    net.sgen.loc[grid.sgen_ids, "p_mw"] = sgen_p_kw / 1000.0
    net.sgen["scaling"] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pp.runpp(net, tolerance_mva=1e-10, max_iteration=30)
    return net


def ours(grid, load_p_kw, load_q_kvar, sgen_p_kw, storage_p_kw=None):
    p = grid.on_buses("load", load_p_kw[None]) - grid.on_buses("sgen", sgen_p_kw[None])
    if grid.storage_ids.size:
        storage = np.zeros(grid.storage_ids.size) if storage_p_kw is None else storage_p_kw
        p = p + grid.on_buses("storage", storage[None])
        q_storage = grid.net.storage.loc[grid.storage_ids, "q_mvar"].to_numpy() * 1000.0
        assert not np.any(q_storage), "the reference keeps the storage's q: this test assumes SimBench's 0"
    q = grid.on_buses("load", load_q_kvar[None]) - grid.on_buses("sgen", np.zeros((1, grid.sgen_ids.size)))
    result = power_flow.solve(grid.feeder, p, q)
    assert result.all_converged
    return result, branches.branch_flows(grid.feeder, result.v_pu)


def assert_matches(grid, net, result, flows):
    """Voltages to `VOLTAGE_TOLERANCE_PU`, loadings to 0.1 %; returns the largest differences (p.u., %)."""
    in_service = [b for b in grid.bus_index]
    expected = net.res_bus.loc[in_service, "vm_pu"].to_numpy()
    got = result.vm_pu.numpy()[0, [grid.bus_index[b] for b in in_service]]
    np.testing.assert_allclose(got, expected, rtol=0, atol=VOLTAGE_TOLERANCE_PU)
    loading = flows.loading_percent.numpy()[0]
    reference_loading = np.array(
        [net[f"res_{name.split()[0]}"].at[int(name.split()[1]), "loading_percent"] for name in grid.feeder.branch_names]
    )
    np.testing.assert_allclose(loading, reference_loading, rtol=1e-3, atol=1e-3)
    return float(np.abs(got - expected).max()), float(np.abs(loading - reference_loading).max())


def profile_steps(grid, count_random=1, seed=0):
    """The year's peak-load quarter-hour, its PV peak and ``count_random`` drawn ones, as element powers (load p,
    load q, sgen p, storage p)."""
    profiles = simbench.get_absolute_values(grid.net, profiles_instead_of_study_cases=True)
    load_p = profiles[("load", "p_mw")][list(grid.load_ids)].to_numpy() * 1000.0
    load_q = profiles[("load", "q_mvar")][list(grid.load_ids)].to_numpy() * 1000.0
    sgen_p = profiles[("sgen", "p_mw")][list(grid.sgen_ids)].to_numpy() * 1000.0
    storage = profiles.get(("storage", "p_mw"))
    storage_p = (
        storage[list(grid.storage_ids)].to_numpy() * 1000.0 if grid.storage_ids.size else np.zeros((len(load_p), 0))
    )
    rng = np.random.default_rng(seed)
    steps = [int(load_p.sum(axis=1).argmax()), int(sgen_p.sum(axis=1).argmax()) if sgen_p.size else 0]
    steps += [int(s) for s in rng.integers(0, len(load_p), count_random)]
    return [(load_p[t], load_q[t], sgen_p[t], storage_p[t]) for t in steps]


def ev_kw(grid):
    """11 kW charging at as many loads (households, in index order) as half the transformers' rating carries, at
    most one per load: one per household on 1-LV-semiurb4, fewer where a small transformer feeds many (at the
    year's peak, 99 EVs on 1-LV-rural2's 160 kVA are past the point of voltage collapse, for NR too)."""
    rating_kw = grid.net.trafo["sn_mva"].sum() * 1000.0
    count = min(grid.load_ids.size, int(0.5 * rating_kw // EV_KW))
    return np.where(np.arange(grid.load_ids.size) < count, EV_KW, 0.0)


def check_grid(code):
    grid = grids.load(f"simbench:{code}")
    worst = (0.0, 0.0)
    for load_p, load_q, sgen_p, storage_p in profile_steps(grid):
        with_ev = load_p + ev_kw(grid)
        result, flows = ours(grid, with_ev, load_q, sgen_p, storage_p)
        dv, dloading = assert_matches(grid, reference(grid, with_ev, load_q, sgen_p, storage_p), result, flows)
        worst = (max(worst[0], dv), max(worst[1], dloading))
    print(f"{code}: largest |dV| {worst[0]:.1e} p.u., |d loading| {worst[1]:.1e} % against pandapower NR")
    return grid


def test_one_low_voltage_grid_matches_pandapower_at_profile_steps_with_evs():
    grid = check_grid("1-LV-semiurb4--0-sw")
    feeder = grid.feeder
    assert feeder.rated and feeder.multi_level and feeder.slack_vm_pu == pytest.approx(1.025)
    assert [n.split()[0] for n in feeder.branch_names].count("trafo") == 1
    assert feeder.n_buses == 44 and grid.load_ids.size == 41


@pytest.mark.slow
@pytest.mark.parametrize("code", EVERY_RADIAL)
def test_every_radial_simbench_lv_and_mv_grid_matches_pandapower(code):
    check_grid(code)


@pytest.mark.slow
@pytest.mark.parametrize("code", MESHED)
def test_the_meshed_simbench_grids_are_refused_naming_their_loops(code):
    with pytest.raises(feeders.FeederError) as raised:
        feeders.load(f"simbench:{code}")
    assert raised.value.problems and all("closes a loop through" in p for p in raised.value.problems)


def test_the_year_s_peak_with_an_ev_per_household_overloads_the_transformer_before_the_band():
    """The issue's figures for 1-LV-semiurb4 (11 kW per household at the year's peak): 145 % and 0.958 p.u."""
    grid = grids.load("simbench:1-LV-semiurb4--0-sw")
    load_p, load_q, sgen_p, _ = profile_steps(grid, count_random=0)[0]
    result, flows = ours(grid, load_p + EV_KW, load_q, sgen_p)
    trafo = grid.feeder.branch_names.index("trafo 0")
    assert flows.loading_percent[0, trafo] == pytest.approx(145, abs=1)
    assert float(result.vm_pu.min()) == pytest.approx(0.958, abs=0.001)


def test_gradients_of_voltages_and_loadings_match_finite_differences():
    grid = grids.load("simbench:1-LV-rural1--0-sw")
    feeder = grid.feeder
    load_p, load_q, sgen_p, _ = profile_steps(grid, count_random=0)[0]
    p0 = grid.on_buses("load", (load_p + 3 * EV_KW)[None]) - grid.on_buses("sgen", sgen_p[None])
    q0 = grid.on_buses("load", load_q[None])
    weights = torch.linspace(0.5, 1.5, feeder.n_branches, dtype=torch.float64)

    def objective(p):
        result = power_flow.solve(feeder, p, torch.as_tensor(q0))
        loading = branches.branch_flows(feeder, result.v_pu).loading_percent
        return (loading * weights).sum() + 1e3 * result.vm_pu.sum()

    p = torch.tensor(p0, requires_grad=True)
    objective(p).backward()
    assert p.grad is not None
    analytic = p.grad.numpy()[0]
    bus_rows = np.flatnonzero(feeder.pd_kw > 0)[:4]
    for b in bus_rows:
        estimates = []
        for h in (1e-2, 2e-2):
            up, down = p0.copy(), p0.copy()
            up[0, b] += h
            down[0, b] -= h
            with torch.no_grad():
                estimates.append((float(objective(torch.tensor(up))) - float(objective(torch.tensor(down)))) / (2 * h))
        # Central differences err by O(h^2): the h and 2h estimates differ by about 3x the error of the first;
        # the rounding term eps |f| / h is below 1e-10 here.
        truncation = abs(estimates[1] - estimates[0])
        assert abs(analytic[b] - estimates[0]) <= truncation + 1e-8, (b, analytic[b], estimates)


def test_loading_sensitivities_match_finite_differences():
    grid = grids.load("simbench:1-LV-semiurb4--0-sw")
    feeder = grid.feeder
    p = (feeder.pd_kw * 4.0)[None, :]
    q = feeder.qd_kvar[None, :]
    analytic = branches.loading_sensitivities(feeder, p, q)
    for b in (5, 20, 40):
        h = 1e-3
        up, down = p.copy(), p.copy()
        up[0, b] += h
        down[0, b] -= h
        fd = (
            branches.loading_sensitivities(feeder, up, q).loading_percent
            - branches.loading_sensitivities(feeder, down, q).loading_percent
        ) / (2 * h)
        np.testing.assert_allclose(analytic.d_loading_d_p[0, :, b], fd[0], rtol=1e-5, atol=1e-7)


def test_grid_sensitivities_are_the_voltage_and_loading_sensitivities_from_one_factorisation():
    """The LPs' one call gives what the two do apart: the same products of the same solution, so the same bits."""
    feeder = grids.load("simbench:1-LV-semiurb4--0-sw").feeder
    p = np.stack([feeder.pd_kw * 2.0, feeder.pd_kw * 4.0])
    q = np.stack([feeder.qd_kvar, feeder.qd_kvar])
    vm, jacobian, loading = branches.grid_sensitivities(feeder, p, q)
    vm_apart, jacobian_apart = power_flow.voltage_sensitivities(feeder, p, q)
    np.testing.assert_array_equal(vm, vm_apart)
    np.testing.assert_array_equal(jacobian, jacobian_apart)
    assert loading is not None
    apart = branches.loading_sensitivities(feeder, p, q)
    np.testing.assert_array_equal(loading.loading_percent, apart.loading_percent)
    np.testing.assert_array_equal(loading.d_loading_d_p, apart.d_loading_d_p)
    assert branches.grid_sensitivities(feeders.load("34bus"), *(np.zeros((1, 34)),) * 2)[2] is None


# Small networks built with pandapower: what the importer keeps and what it must refuse.


def small_net(*, with_trafo=True):
    """A 20/0.4 kV substation feeding three LV buses in a row (bus 0 is the MV slack)."""
    net = pp.create_empty_network(sn_mva=1.0)
    mv = pp.create_bus(net, vn_kv=20.0, name="MV")
    lv = [pp.create_bus(net, vn_kv=0.4, name=f"LV{k}") for k in range(4)]
    pp.create_ext_grid(net, mv, vm_pu=1.02)
    if with_trafo:
        pp.create_transformer(net, mv, lv[0], std_type="0.4 MVA 20/0.4 kV")
    for a, b in itertools.pairwise(lv):
        pp.create_line(net, a, b, length_km=0.1, std_type="NAYY 4x150 SE")
    for bus in lv[1:]:
        pp.create_load(net, bus, p_mw=0.03, q_mvar=0.01)
    pp.create_sgen(net, lv[2], p_mw=0.02)
    return net, mv, lv


def import_net(net, name="test"):
    return grids.from_pandapower(net, name=name)


def problems_of(net):
    with pytest.raises(feeders.FeederError) as raised:
        import_net(net)
    return raised.value.problems


def solve_nominal(grid):
    net = grid.net
    load_p = net.load.loc[grid.load_ids, "p_mw"].to_numpy() * 1000.0
    load_q = net.load.loc[grid.load_ids, "q_mvar"].to_numpy() * 1000.0
    sgen_p = net.sgen.loc[grid.sgen_ids, "p_mw"].to_numpy() * 1000.0
    result, flows = ours(grid, load_p, load_q, sgen_p)
    assert_matches(grid, reference(grid, load_p, load_q, sgen_p), result, flows)


def test_a_users_network_saved_with_to_json_runs_under_its_name(tmp_path):
    net, _, _ = small_net()
    path = tmp_path / "my grid.json"
    pp.to_json(net, str(path))
    name = f"pandapower:{path}"
    feeder = feeders.load(name)
    assert feeder.name == name and feeder.n_buses == 5 and feeder.charger_placement == "load"
    assert scenario.default_chargers(name) == 3
    solve_nominal(grids.load(name))


@pytest.mark.parametrize("variant", ["parallel lines", "parallel trafos", "bus-bus switch", "open far end",
                                     "tap", "out of service", "shunt"])  # fmt: skip
def test_network_variants_match_pandapower(variant):
    net, mv, lv = small_net()
    if variant == "parallel lines":
        pp.create_line(net, lv[0], lv[1], length_km=0.2, std_type="NAYY 4x50 SE")
        net.line.loc[1, "parallel"] = 2
    elif variant == "parallel trafos":
        pp.create_transformer(net, mv, lv[0], std_type="0.25 MVA 20/0.4 kV")
    elif variant == "bus-bus switch":
        extra = pp.create_bus(net, vn_kv=0.4, name="joined")
        pp.create_switch(net, lv[3], extra, et="b", closed=True)
        pp.create_load(net, extra, p_mw=0.01)
    elif variant == "open far end":  # a cable left open at its far end still draws its charging current
        spare = pp.create_bus(net, vn_kv=0.4, name="spare")
        line = pp.create_line(net, lv[1], spare, length_km=2.0, std_type="NA2XS2Y 1x95 RM/25 12/20 kV")
        net.line.loc[line, "c_nf_per_km"] = 2000.0
        pp.create_switch(net, spare, line, et="l", closed=False)
        pp.create_switch(net, spare, lv[1], et="b", closed=False)  # an open bus-bus switch joins nothing
        pp.create_line(net, lv[3], spare, length_km=0.05, std_type="NAYY 4x150 SE")
    elif variant == "tap":
        net.trafo["tap_changer_type"] = "Ratio"
        net.trafo["tap_pos"] = net.trafo["tap_neutral"] + 2
    elif variant == "shunt":  # a capacitor bank, half of it switched in
        pp.create_shunt(net, lv[3], q_mvar=-0.05, p_mw=0.001, step=1, max_step=2)
    elif variant == "out of service":
        dead = pp.create_bus(net, vn_kv=0.4, name="dead", in_service=False)
        pp.create_line(net, lv[2], dead, length_km=0.1, std_type="NAYY 4x150 SE")
        pp.create_load(net, dead, p_mw=0.5)
    grid = import_net(net)
    solve_nominal(grid)


BAD_NETWORKS = {
    "loop": (
        "line 3 closes a loop through 4 buses (bus 4 (LV3), bus 3 (LV2), bus 2 (LV1), bus 1 (LV0))",
        "must be radial",
    ),
    "three-winding": ("trafo3w 0: a three-winding transformer is not supported",),
    "no external grid": ("no external grid in service",),
    "two external grids": ("2 external grids in service (ext_grid 0, 1)",),
    "zero impedance": ("line 1 (bus 2 (LV1) -> bus 3 (LV2)): series impedance r=0, x=0 p.u.",),
    "isolated bus": ("1 bus(es) not connected to the external grid: bus 5 (island)",),
    "voltage-controlled generator": ("gen 0: a voltage-controlled generator (PV bus) is not supported",),
    "lines between levels": ("line 3 (bus 0 (MV) -> bus 4 (LV3)): joins 20 kV and 0.4 kV buses",),
    "constant-impedance load": ("load 0: const_z_p_percent != 0",),
}


def spoil(net, mv, lv, case):
    if case == "loop":
        pp.create_line(net, lv[3], lv[0], length_km=0.1, std_type="NAYY 4x150 SE")
    elif case == "three-winding":
        hv = pp.create_bus(net, vn_kv=110.0)
        pp.create_transformer3w(net, hv, mv, lv[0], std_type="63/25/38 MVA 110/20/10 kV")
    elif case == "no external grid":
        net.ext_grid.loc[0, "in_service"] = False
    elif case == "two external grids":
        pp.create_ext_grid(net, lv[3])
    elif case == "zero impedance":
        net.line.loc[1, "length_km"] = 0.0
    elif case == "isolated bus":
        pp.create_bus(net, vn_kv=0.4, name="island")
    elif case == "voltage-controlled generator":
        pp.create_gen(net, lv[2], p_mw=0.01, vm_pu=1.0)
    elif case == "lines between levels":
        pp.create_line(net, mv, lv[3], length_km=0.1, std_type="NAYY 4x150 SE")
    elif case == "constant-impedance load":
        net.load.loc[0, "const_z_p_percent"] = 50.0


@pytest.mark.parametrize("case", BAD_NETWORKS)
def test_a_network_the_importer_cannot_take_is_refused_with_its_problem(case):
    net, mv, lv = small_net()
    spoil(net, mv, lv, case)
    message = "; ".join(problems_of(net))
    for expected in BAD_NETWORKS[case]:
        assert expected in message


def test_every_problem_is_named_at_once():
    net, mv, lv = small_net()
    for case in ("three-winding", "zero impedance", "voltage-controlled generator", "constant-impedance load"):
        spoil(net, mv, lv, case)
    assert len(problems_of(net)) == 4


def test_an_imported_grid_has_no_rl_adn_tables():
    with pytest.raises(feeders.FeederError, match="no RL-ADN tables"):
        feeders.load("simbench:1-LV-rural1--0-sw").to_tables()


def test_element_problems_are_named_with_the_topology_ones():
    """A NaN load and a loop in one net: both in the one error (the elements are checked before the topology's
    verdict), and a net of buses without any branch gets its own message."""
    net, mv, lv = small_net()
    spoil(net, mv, lv, "loop")
    net.load.loc[1, "p_mw"] = np.nan
    message = "; ".join(problems_of(net))
    assert "load 1: p_mw or q_mvar is not a finite number" in message and "closes a loop" in message
    lonely = pp.create_empty_network()
    pp.create_ext_grid(lonely, pp.create_bus(lonely, vn_kv=0.4))
    assert problems_of(lonely) == ["no line or transformer in service: a network needs at least one branch"]


def test_bad_names_and_files_get_one_clear_error(tmp_path):
    with pytest.raises(feeders.FeederError, match="unknown SimBench code 'no-such-grid'"):
        feeders.load("simbench:no-such-grid")
    with pytest.raises(feeders.FeederError, match="no pandapower network file"):
        feeders.load(f"pandapower:{tmp_path / 'missing.json'}")
    junk = tmp_path / "junk.json"
    junk.write_text('{"not": "a net"}')
    with pytest.raises(feeders.FeederError, match=r"is not a network saved with pandapower\.to_json"):
        feeders.load(f"pandapower:{junk}")
    with pytest.raises(feeders.FeederError, match="simbench:<code>"):
        feeders.load("lv-grid")


def test_a_meshed_simbench_grid_is_refused_naming_its_loops():
    """SimBench's MV grids are rings run open at their switches: closing every switch meshes them."""
    net = grids.load_net("simbench:1-MV-semiurb--0-sw")
    opened = int((~net.switch["closed"]).sum())
    net.switch["closed"] = True
    with pytest.raises(feeders.FeederError) as raised:
        grids.from_pandapower(net, name="meshed")
    assert len(raised.value.problems) >= opened // 2
    assert all("closes a loop through" in p and "(open a switch in the loop)" in p for p in raised.value.problems)


# Chargers and the grid's year.


def test_chargers_go_to_load_buses_in_proportion_to_their_load():
    grid = grids.load("simbench:1-LV-semiurb4--0-sw")
    feeder = grid.feeder
    n = 200
    buses = fleet.charger_buses(feeder, n)
    per_bus = np.bincount(buses, minlength=feeder.n_buses)
    quota = n * feeder.pd_kw / feeder.pd_kw.sum()
    assert per_bus.sum() == n and np.all(np.abs(per_bus - quota) < 1.0)  # largest remainders: within one
    assert np.all(per_bus[feeder.pd_kw == 0] == 0)
    paper = fleet.charger_buses(feeders.load("34bus"), 150)  # the paper's feeders keep the even spread
    assert np.array_equal(paper, np.repeat(np.arange(1, 34), [5] * 18 + [4] * 15))


def test_the_simbench_year_sums_every_element_onto_its_bus():
    grid = grids.load("simbench:1-LV-rural1--0-sw")
    series = timeseries.simbench_series(grid.feeder)
    profiles = simbench.get_absolute_values(grid.net, profiles_instead_of_study_cases=True)
    assert len(series) == 35_136 and series.timestamps[0].isoformat() == "2016-01-01T00:00:00+00:00"
    np.testing.assert_allclose(
        series.load_kw.sum(axis=1), profiles[("load", "p_mw")][list(grid.load_ids)].sum(axis=1) * 1000.0, rtol=1e-12
    )
    np.testing.assert_allclose(
        series.pv_kw.sum(axis=1), profiles[("sgen", "p_mw")][list(grid.sgen_ids)].sum(axis=1) * 1000.0, rtol=1e-12
    )
    assert np.all(np.isfinite(series.price_eur_mwh))


def test_train_validation_and_test_days_never_share_a_day():
    stamps = timeseries.simbench_series(feeders.load("simbench:1-LV-rural1--0-sw")).timestamps
    spans = {}
    for split in scenario.DAY_SPLITS:
        starts = scenario.start_days(stamps, split, n_steps=300, step_minutes=15)
        spans[split] = {d + np.timedelta64(k, "D") for d in starts for k in range(4)}
        assert starts
    assert not spans["train"] & spans["validation"] and not spans["train"] & spans["test"]
    assert not spans["validation"] & spans["test"]


def test_days_pick_the_start_and_bad_days_are_refused():
    name = "simbench:1-LV-rural1--0-sw"
    day = scenario.generate(name, n_chargers=13, seed=3, n_steps=96, profiles="simbench", days="2016-01-10")
    assert day.start.isoformat() == "2016-01-10T05:00:00+00:00"
    week = scenario.generate(name, n_chargers=13, seed=3, n_steps=96, profiles="simbench", days="2016-01-10:2016-01-16")
    assert "2016-01-10" <= f"{week.start:%Y-%m-%d}" <= "2016-01-16"
    for bad, match in (("2015-01-01", "no 96-step scenario"), ("soon", "days must be"), ("2016-02-02:2016-02-01",
                       "first <= last")):  # fmt: skip
        with pytest.raises(scenario.ScenarioError, match=match):
            scenario.generate(name, n_chargers=13, seed=3, n_steps=96, profiles="simbench", days=bad)
    with pytest.raises(scenario.ScenarioError, match="needs a simbench:<code> feeder"):
        scenario.generate("34bus", n_chargers=13, seed=3, profiles="simbench")
