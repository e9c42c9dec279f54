"""The stack's DSO when it speaks OpenADR 3 (``--dso-interface openadr3``): what it publishes on its VTN once the VTN
is up (`stack.openadr`: the program, the CPO's VEN, each site's limits over its replayed days, the safe-mode event),
from a congestion profile or from its own network and forecast, and the new versions it publishes during the day
(``--vtn-republish-steps``)."""

from __future__ import annotations

from typing import Any

from simulator.physics.fleet import EVParameters

from .config import StackConfig
from .openadr import OpenAdrFiles, grid_limits, publish, publisher

__all__ = ["publish_limits", "republish", "stack_grid_limits"]


def publish_limits(config: StackConfig) -> dict[str, Any]:
    """A stack's DSO publishes its program, the CPO's VEN and each site's limits over its replayed days."""
    site_kw = {spec.site: spec.chargers * EVParameters().max_charge_kw for spec in config.site_specs}
    base = {site: config.vtn_base_kw or 0.5 * kw for site, kw in site_kw.items()}
    cut = {site: config.vtn_cut_kw or 0.1 * kw for site, kw in site_kw.items()}
    starts = {spec.site: config.replay_start(k) for k, spec in enumerate(config.site_specs)}
    steps = config.steps * (config.days or 7)  # a replay until stopped: a week of limits
    limits = stack_grid_limits(config) if config.vtn_limits == "grid" else None
    return publish(OpenAdrFiles(config.openadr_folder), starts=starts, steps=steps, base_kw=base, cut_kw=cut,
                   safe_kw=cut, limits=limits)  # fmt: skip


def stack_grid_limits(config: StackConfig, made_at: int = 0) -> dict[str, tuple[list[float], list[float]]]:
    """Each site's limits from the DSO's network and its forecast made at step ``made_at`` of the first day."""
    from simulator.physics.scenario_source import ScenarioSource

    found = {}
    for k, spec in enumerate(config.site_specs):
        case = config.stack_settings().replay_case() | {"feeder": spec.feeder, "chargers": spec.chargers,
                                                        "scenario_index": config.site_scenario_index(k)}  # fmt: skip
        source = ScenarioSource(**case)
        days = [source.day(d) for d in range(config.days or 7)]
        found[spec.site] = grid_limits(source.feeder, days, made_at=made_at,
                                       max_kw=spec.chargers * EVParameters().max_charge_kw)  # fmt: skip
    return found


def republish(config: StackConfig, published: dict[str, Any], step: int) -> bool:
    """With --vtn-republish-steps: at every such step of the first day, the rest of it from the DSO's forecast made
    then, as a new version of each site's event; True when it published."""
    every = config.vtn_republish_steps
    if not (config.openadr and config.vtn_limits == "grid" and every and 0 < step < config.steps) or step % every:
        return False
    dso, _ = publisher(OpenAdrFiles(config.openadr_folder))
    for site, (import_kw, export_kw) in stack_grid_limits(config, made_at=step).items():
        dso.new_limits(published["sites"][site]["event"], import_kw, export_kw)
    return True
