"""The scenario a stack replays, identical in every service that needs it (the DSO feed and the simulator)."""

from __future__ import annotations

from functools import lru_cache

from services.settings import StackSettings
from simulator import feeders, scenario
from simulator.scenario import Scenario

STEP_MINUTES = 15


class ScenarioSource:
    """Day ``d`` of a replay is scenario ``scenario_index + d`` of the seed (or of the file, cycling)."""

    def __init__(self, settings: StackSettings) -> None:
        self.settings = settings
        self.feeder = feeders.load(settings.feeder)
        self._frozen = scenario.load_scenarios(settings.scenario_file) if settings.scenario_file else None
        if self._frozen is not None:
            for k, frozen in enumerate(self._frozen):
                if frozen.feeder != settings.feeder or frozen.n_chargers != settings.chargers:
                    raise scenario.ScenarioError(
                        f"{settings.scenario_file} scenario {k} is {frozen.feeder}/{frozen.n_chargers} chargers, "
                        f"the stack runs {settings.feeder}/{settings.chargers}"
                    )
        self.n_steps = self.day(0).n_steps

    @lru_cache(maxsize=4)  # noqa: B019 - one source per process, a handful of days
    def day(self, day: int) -> Scenario:
        index = self.settings.scenario_index + day
        if self._frozen is not None:
            return self._frozen[index % len(self._frozen)]
        return scenario.generate(
            self.feeder,
            seed=self.settings.seed * 100_003 + index,  # the derivation of scenario.generate_many
            n_chargers=self.settings.chargers,
            n_steps=self.settings.steps,
        )

    def locate(self, step: int) -> tuple[Scenario, int]:
        """The scenario holding a global step, and the step's index in it."""
        day, t = divmod(step, self.n_steps)
        return self.day(day), t
