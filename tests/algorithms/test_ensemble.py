"""The mean of several taught actors as one checkpoint: it acts as the members' mean, every command reads it, and
members that cannot be averaged are refused with every reason."""

import pytest
import torch

from cpo_agent.algorithms import checkpoints, ensemble, imitate
from cpo_agent.algorithms.checkpoints import ForecastActorPolicy, MeanActor
from cpo_agent.algorithms.ensemble import EnsembleArgs
from cpo_agent.algorithms.evaluation import evaluate_policy
from cpo_agent.algorithms.imitate import ImitateArgs
from cpo_agent.algorithms.registry import PolicyError, load_policy, shipped_checkpoint
from simulator.physics import scenario
from simulator.physics.forecast import dso_forecast
from tests.algorithms import rounding

CHARGERS, STEPS = 8, 48


@pytest.fixture(scope="module")
def members(tmp_path_factory):
    """Two taught actors of one case, other network seeds, the same demonstrated day."""
    root = tmp_path_factory.mktemp("members")
    paths = []
    for seed in (0, 1):
        args = ImitateArgs(out=root / f"s{seed}", chargers=CHARGERS, n_steps=STEPS, demos=1, epochs=1, seed=seed,
                           validation_scenarios=1, demo_cache=root / "demos", hidden=(16,), port_width=8)  # fmt: skip
        paths.append(imitate.run(args))
    return paths


def test_the_ensemble_acts_as_the_mean_of_its_members(tmp_path, grid, members):
    out = tmp_path / "mean.pt"
    ensemble.main(["--members", *map(str, members), "--out", str(out)])
    policy = load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=out)
    assert isinstance(policy, ForecastActorPolicy) and isinstance(policy.actor, MeanActor)
    assert policy.metadata["ensemble_members"] == 2 and "ensemble --members" in policy.metadata["command"]
    singles = [load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=path) for path in members]
    day = scenario.generate(grid, seed=3, n_chargers=CHARGERS, n_steps=STEPS)
    observation = torch.rand(4, policy.layout.size, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    forecasts = [dso_forecast(day, t, horizon=policy.forecast_horizon, seed=1) for t in range(4)]
    for agent in (policy, *singles):
        agent.take_forecasts(forecasts)
    mean = torch.stack([single.act(observation) for single in singles]).mean(dim=0)
    assert not torch.equal(singles[0].act(observation), singles[1].act(observation))  # two different members
    # deciding, the members run stacked (another float32 summation order than each one's own pass): both that and
    # the mean of the single files lie within the rounding tolerance of the exact mean
    inputs = torch.cat([observation, policy.reading.features(observation, forecasts, policy.layout,
                                                             grid.s_base_kva)], dim=1)  # fmt: skip
    exact, deviation = rounding.actor_deviation(policy.actor, inputs)
    for actions in (policy.act(observation), mean):
        assert ((actions - exact).abs() / (rounding.SIGMAS * deviation)).max().item() <= 1


def test_the_stacked_members_follow_their_weights(tmp_path, grid, members):
    """The stacked copy of the members' weights is made again when a weight is written to, and equals the
    members' own passes (what runs with gradients) within the rounding tolerance before and after."""
    out = tmp_path / "mean.pt"
    checkpoints.save(out, ensemble.combine(EnsembleArgs(members=tuple(members), out=out)))
    actor = load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=out).actor
    assert isinstance(actor, MeanActor)
    size = actor.layout.size + actor.extra
    inputs = torch.rand(3, size, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    with torch.no_grad():
        before = actor(inputs.float())
        actor.members[1].head[-1][-1].bias.add_(0.5)  # an in-place edit: the last layer's bias of one member
        after = actor(inputs.float())
    exact, deviation = rounding.actor_deviation(actor, inputs)
    assert (after - before).abs().min().item() > 1e-3  # every action moved: the stacked weights are the new ones
    for actions in (after, actor(inputs.float()).detach()):  # stacked, then each member's own pass (gradients on)
        assert ((actions.double() - exact).abs() / (rounding.SIGMAS * deviation)).max().item() <= 1


def test_an_ensemble_runs_through_the_evaluation_and_the_shield(tmp_path, grid, members):
    out = tmp_path / "mean.pt"
    checkpoints.save(out, ensemble.combine(EnsembleArgs(members=tuple(members), out=out)))
    policy = load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=out)
    days = scenario.generate_many(grid, count=2, seed=5, n_chargers=CHARGERS, n_steps=STEPS)
    assert len(evaluate_policy(policy, grid, days, shield=True).scenarios) == 2
    assert [m["file"] for m in policy.metadata["members"]] == [str(path) for path in members]
    forged = tmp_path / "plain.pt"  # an ensemble file claiming actors that read no forecast: refused, not misread
    checkpoints.save(forged, {**checkpoints.load(out), "forecast_features": 0})
    with pytest.raises(PolicyError, match="ensemble of actors that read no forecast"):
        load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=forged)


def test_members_that_cannot_be_averaged_are_refused_with_every_reason(tmp_path, members):
    other = ImitateArgs(out=tmp_path / "ten", chargers=10, n_steps=STEPS, demos=1, epochs=1, validation_scenarios=1,
                        demo_cache=tmp_path / "demos", hidden=(16,), port_width=8)  # fmt: skip
    ten_ports = imitate.run(other)
    td3 = shipped_checkpoint("td3", "34bus", 150)
    with pytest.raises(checkpoints.CheckpointError) as caught:
        ensemble.combine(EnsembleArgs(members=(members[0], ten_ports, td3), out=tmp_path / "x.pt"))
    message = str(caught.value)
    assert f"{td3}: reads no forecast" in message
    assert f"{ten_ports}: n_chargers 10 differs" in message and f"{td3}: algo 'td3' differs" in message
    with pytest.raises(checkpoints.CheckpointError, match="two or more"):
        ensemble.combine(EnsembleArgs(members=(members[0],), out=tmp_path / "x.pt"))
    with pytest.raises(SystemExit, match="cannot average"):
        ensemble.main(["--members", str(members[0]), str(td3), "--out", str(tmp_path / "x.pt")])
    assert not (tmp_path / "x.pt").exists()


def test_a_member_naming_the_default_reading_averages_with_one_that_names_none(tmp_path, grid, members):
    """Older files name no forecast windows and read the default; newer ones name them (an empty list of totals):
    the same reading, so they average; another reading does not."""
    bare, named, other = (tmp_path / f"{k}.pt" for k in ("bare", "named", "other"))
    payload = checkpoints.load(members[0])
    unnamed = ("forecast_windows", "forecast_total_windows")
    checkpoints.save(bare, {key: value for key, value in payload.items() if key not in unnamed})
    checkpoints.save(named, {**checkpoints.load(members[1]), "forecast_total_windows": []})
    combined = ensemble.combine(EnsembleArgs(members=(bare, named), out=tmp_path / "x.pt"))
    assert combined["forecast_windows"] == checkpoints.load(members[0])["forecast_windows"]
    checkpoints.save(other, {**checkpoints.load(members[1]), "forecast_windows": [[1, 8], [8, 16]]})
    with pytest.raises(checkpoints.CheckpointError, match="reads the forecast as"):
        ensemble.combine(EnsembleArgs(members=(bare, other), out=tmp_path / "y.pt"))


@pytest.mark.parametrize("count", [10**9, 3, 1, -2, 2.0, "2"])
def test_a_file_whose_member_count_is_not_its_weights_is_refused_before_building_any(tmp_path, grid, members, count):
    """A huge, short, negative or non-integer ``ensemble_members`` is the file's error, said with the path, and no
    network is built for it (a billion would not fit in memory); weights that do not fit the config likewise."""
    out = tmp_path / "mean.pt"
    checkpoints.save(out, ensemble.combine(EnsembleArgs(members=tuple(members), out=out)))
    forged = tmp_path / "forged.pt"
    checkpoints.save(forged, {**checkpoints.load(out), "ensemble_members": count})
    with pytest.raises(PolicyError, match=f"{forged}: ensemble_members .*, but its weights hold 2 members"):
        load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=forged)
    payload = checkpoints.load(members[0])
    del payload["actor"][next(iter(payload["actor"]))]
    checkpoints.save(forged, payload)
    with pytest.raises(PolicyError, match="its actor's weights do not fit its config"):
        load_policy("pi_td3", feeder=grid, n_chargers=CHARGERS, checkpoint=forged)
