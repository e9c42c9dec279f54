"""The days a replay runs through: each source keeps its own, so a DSO feed serving several sites (one source per
site) makes each day once and not at every step."""

from simulator.physics import scenario
from simulator.physics.scenario_source import ScenarioSource


def test_sources_side_by_side_each_make_a_day_once(monkeypatch):
    made = []
    generate = scenario.generate

    def counted(feeder, **kwargs):
        made.append((feeder.name, kwargs["seed"]))
        return generate(feeder, **kwargs)

    monkeypatch.setattr(scenario, "generate", counted)
    sources = [ScenarioSource("34bus", chargers=6, seed=1, scenario_index=k, steps=8) for k in range(3)]
    made.clear()  # each made its first day to learn the day's length
    for step in range(2 * 8):  # two days of every source, the sites' steps interleaved as the feed gets them
        days = [source.locate(step)[0] for source in sources]
        assert [day is source.locate(step)[0] for day, source in zip(days, sources, strict=True)] == [True] * 3
    assert sorted(made) == [("34bus", 100_003 + k + 1) for k in range(3)]  # day 1 of each, once
    assert [len(source._days) for source in sources] == [2] * 3
    sources[0].locate(2 * 8)  # a third day: the oldest goes
    assert sorted(sources[0]._days) == [1, 2]
