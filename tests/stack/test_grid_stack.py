"""The whole stack on a DSO's own grid: a SimBench LV grid with its transformer, through OCPP, on a day of its year."""

import json

import numpy as np
import pytest

from benchmarks.common import free_port
from dso_feed.feed import topology_message
from services.records import Records, connect
from services.schemas import Topology
from services.sites import feeder_id_of, parse_sites
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from stack.local import LocalStack, StackConfig, StackError

pytestmark = pytest.mark.stack

GRID = "simbench:1-LV-semiurb4--0-sw"
STEPS = 96
CHARGERS = 82
"""Two per household: with one, the day's EVs (22 kW each) never load the 400 kVA transformer past its rating."""


def congested_day():
    """A day of the grid's test split (2016-10-01) on which charging at full power overloads the transformer."""
    return scenario.generate(GRID, n_chargers=CHARGERS, seed=4, n_steps=STEPS, profiles="simbench", days="test")


def test_a_simbench_grid_runs_through_ocpp(tmp_path):
    day = congested_day()
    path = tmp_path / "day.npz"
    scenario.save_scenarios(path, [day])
    config = StackConfig(
        out=tmp_path / "stack", feeder=GRID, chargers=CHARGERS, scenario_file=path, chargers_via="ocpp", policy="cafap",
        router_port=free_port(), http_port=free_port(), csms_port=free_port(),
    )  # fmt: skip
    assert scenario.default_chargers(GRID) == 41  # one per household (load) by default
    assert config.site_specs[0].feeder_id == "simbench-1-LV-semiurb4--0-sw"
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        status = stack.get_json("/status")
    csms = json.loads((config.out / "csms_summary.json").read_text())
    assert summary["missed_setpoints"] == 0 and summary["rejected"] == {}
    assert status["decisions"] == {"normal": STEPS} and status["topology_verified"]
    assert csms["records"]["lost"] == 0 and csms["rejected"] == {}
    online = summary["days"][0]
    # Offline, the same heuristic: charging at full power overloads the transformer; the agent's shield keeps every
    # branch at its rating, so the online day has fewer overloaded branch-steps for the same satisfaction.
    env = ChargingEnv(feeders.load(GRID), n_chargers=day.n_chargers)
    env.reset([day])
    for _ in range(STEPS):
        env.step(np.ones((1, day.n_chargers)))
    alone = env.metrics.per_scenario()[0]
    assert alone["overloaded_branch_steps"] > 0 and alone["worst_loading_pct"] > 100
    assert online["overloaded_branch_steps"] < alone["overloaded_branch_steps"]
    assert online["worst_loading_pct"] <= 100.5  # the linearised shield's residual, checked exactly each step
    assert Records(connect(config.records_url)).sessions()


def test_the_dsos_topology_of_a_multi_level_grid_carries_its_levels_ratings_and_shunts():
    feeder = feeders.load(GRID)
    message = topology_message(feeder)
    assert message.bus_vn_kv is not None and sorted(set(message.bus_vn_kv)) == [0.4, 20.0]
    assert message.rating_to_ka is not None and all(r is not None for r in message.rating_to_ka)
    assert message.slack_vm_pu == pytest.approx(1.025) and message.branch_names is not None
    again = Topology.model_validate_json(message.model_dump_json())
    assert again == message
    paper = topology_message(feeders.load("34bus"))  # the paper's feeders publish what they did before
    assert paper.bus_vn_kv is None and paper.rating_from_ka is None and paper.slack_vm_pu == 1.0


def test_grid_names_in_sites_and_keys(tmp_path):
    assert feeder_id_of(GRID) == "simbench-1-LV-semiurb4--0-sw"
    assert feeder_id_of("pandapower:/grids/my net.json") == "pandapower-my_net"
    sites = parse_sites(f"{GRID}:2:10,34bus:1", chargers=150)
    assert [(s.feeder, s.feeder_id, s.chargers) for s in sites] == [
        (GRID, "simbench-1-LV-semiurb4--0-sw-1", 10),
        (GRID, "simbench-1-LV-semiurb4--0-sw-2", 10),
        ("34bus", "34bus", 150),
    ]
    with pytest.raises(StackError, match="unknown SimBench code"):
        StackConfig(out=tmp_path, feeder="simbench:1-LV-nowhere--0-sw")


def test_the_agent_tells_every_level_field_of_a_changed_multi_level_topology():
    """The gate compares what a multi-level topology adds (ratios, levels, the slack's voltage, ratings, shunts)
    with its policy's grid: each change is named and the agent goes grid_safe; the DSO's own message is accepted;
    a NaN cannot even be sent (the schema's finite floats)."""
    import pydantic

    from cpo_agent.service.gate import InputGate, Limits
    from services.keys import Keys

    feeder = feeders.load(GRID)
    limits = Limits(feed_timeout_s=1.0, max_feed_age_steps=2)
    keys = Keys(feeder_id_of(GRID), "site1")
    gate = InputGate(keys=keys, feeder=feeder, n_chargers=41, limits=limits, fleet_key="fleet", wants_forecast=False)
    message = topology_message(feeder)
    assert gate.topology_difference(message) is None
    changes = {
        "transformer ratios": {"tap_ratio": [r * 1.025 for r in message.tap_ratio or []]},
        "bus voltage levels": {"bus_vn_kv": [v * 2 for v in message.bus_vn_kv or []]},
        "substation voltages": {"slack_vm_pu": 1.0},
        "ratings at the receiving ends": {"rating_to_ka": [r / 2 for r in message.rating_to_ka or [] if r]},
        "branch shunts": {"branch_shunt_pu": [(0.0, 0.0, 0.0, 0.0)] * feeder.n_branches},
    }
    for what, update in changes.items():
        difference = gate.topology_difference(message.model_copy(update=update))
        assert difference is not None and what in difference, (what, difference)
    with pytest.raises(pydantic.ValidationError):
        Topology.model_validate({**message.model_dump(), "tap_ratio": [float("nan")] * feeder.n_branches})
