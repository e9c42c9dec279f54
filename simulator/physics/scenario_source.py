"""The days a replay runs through, identical wherever they are needed (the DSO feed, the simulator, the
launcher's offline comparison): day ``d`` is scenario ``scenario_index + d`` of a seed, or of a frozen file."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

from simulator.physics import feeders, scenario
from simulator.physics.scenario import Scenario

__all__ = ["ScenarioSource"]


class ScenarioSource:
    """Day ``d`` of a replay is scenario ``scenario_index + d`` of the seed (or of the file, cycling)."""

    def __init__(
        self,
        feeder: str,
        *,
        chargers: int,
        seed: int,
        scenario_index: int = 0,
        scenario_file: Path | None = None,
        steps: int = 96,
        fleet: str = "homogeneous",
        profiles: str = "auto",
    ) -> None:
        self.feeder_name, self.chargers, self.seed, self.steps = feeder, chargers, seed, steps
        self.fleet = fleet
        # A SimBench grid replays its own year's held-out (test) days unless told otherwise.
        self.profiles = scenario.default_profiles(feeder) if profiles == "auto" else profiles
        self.days = "test" if self.profiles == "simbench" else None
        self.scenario_index = scenario_index
        self.feeder = feeders.load(feeder)
        self._frozen = scenario.load_scenarios(scenario_file) if scenario_file else None
        self._days: OrderedDict[int, Scenario] = OrderedDict()
        """The days generated last, this source's own: a DSO feed serving several sites holds one source per
        site, and a cache shared by the class (``lru_cache`` on the method, as it was) thrashed between them, every
        step of every site regenerating its day (23-86 ms each, a feed step later than the agent's 0.5 s wait under
        load)."""
        if self._frozen is not None:
            for k, frozen in enumerate(self._frozen):
                if frozen.feeder != feeder or frozen.n_chargers != chargers:
                    raise scenario.ScenarioError(
                        f"{scenario_file} scenario {k} is {frozen.feeder}/{frozen.n_chargers} chargers, "
                        f"the stack runs {feeder}/{chargers}"
                    )
        self.n_steps = self.day(0).n_steps

    KEPT_DAYS = 2
    """The day asked for and the one before (a step at a day's boundary): with 4 the DSO feed's RSS grew by 25 %
    over the first four days of benchmarks.soak and only then stayed flat."""

    def day(self, day: int) -> Scenario:
        """The scenario of replay day ``day``."""
        if day in self._days:
            self._days.move_to_end(day)
            return self._days[day]
        self._days[day] = made = self._make(day)
        while len(self._days) > self.KEPT_DAYS:
            self._days.popitem(last=False)
        return made

    def _make(self, day: int) -> Scenario:
        index = self.scenario_index + day
        if self._frozen is not None:
            return self._frozen[index % len(self._frozen)]
        return scenario.generate(
            self.feeder,
            seed=self.seed * 100_003 + index,  # the derivation of scenario.generate_many
            n_chargers=self.chargers,
            n_steps=self.steps,
            fleet=self.fleet,
            profiles=self.profiles,
            days=self.days,
        )

    def locate(self, step: int) -> tuple[Scenario, int]:
        """The scenario holding a global step, and the step's index in it."""
        day, t = divmod(step, self.n_steps)
        return self.day(day), t
