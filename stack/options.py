"""The launcher's options checked before anything starts, each error naming the option as the launcher spells it."""

from __future__ import annotations

from typing import Protocol

from services.keys import ChargersVia

__all__ = ["StackError", "check_options"]


class StackError(RuntimeError):
    """A service that did not start, or ended with an error."""


class Options(Protocol):
    """The fields of `stack.config.StackConfig` checked here, read-only as there (it imports this module)."""

    @property
    def routers(self) -> int: ...
    @property
    def forecast(self) -> str: ...
    @property
    def forecast_horizon_steps(self) -> int: ...
    @property
    def mpc_horizon_steps(self) -> int: ...
    @property
    def policy(self) -> str: ...
    @property
    def fleet(self) -> str: ...
    @property
    def profiles(self) -> str: ...
    @property
    def ocpp_versions(self) -> tuple[str, ...]: ...
    @property
    def external_charge_points(self) -> tuple[int, ...]: ...
    @property
    def chargers_via(self) -> ChargersVia: ...
    @property
    def dso_interface(self) -> str: ...
    @property
    def vtn_limits(self) -> str: ...
    @property
    def vtn_republish_steps(self) -> int: ...
    @property
    def vtn_base_kw(self) -> float: ...
    @property
    def vtn_cut_kw(self) -> float: ...


def check_options(config: Options) -> None:
    """The options' values and how they fit together (`StackError`)."""
    if config.routers < 1:
        raise StackError(f"--routers must be at least 1, got {config.routers}")
    if config.forecast not in ("persistence", "dso"):
        raise StackError(f"--forecast must be persistence or dso, got {config.forecast!r}")
    if not 0 <= config.forecast_horizon_steps <= 96 or not 1 <= config.mpc_horizon_steps <= 96:
        raise StackError(f"--forecast-horizon-steps takes 0-96 and --mpc-horizon-steps 1-96, got "
                         f"{config.forecast_horizon_steps} and {config.mpc_horizon_steps}")  # fmt: skip
    planned, published = config.mpc_horizon_steps, config.forecast_horizon_steps
    if config.policy == "mpc" and config.forecast == "dso" and planned > published:
        raise StackError(f"--mpc-horizon-steps {planned} plans beyond the DSO feed's forecast: set "
                         f"--forecast-horizon-steps to at least as many (now {published})")  # fmt: skip
    if config.fleet not in ("homogeneous", "mixed"):
        raise StackError(f"--fleet must be homogeneous or mixed, got {config.fleet!r}")
    if config.profiles not in ("auto", "generated", "simbench") and not config.profiles.startswith("measured:"):
        raise StackError(f"--profiles must be auto, generated, simbench or measured:<path>, got {config.profiles!r}")
    if not config.ocpp_versions or not set(config.ocpp_versions) <= {"1.6", "2.0.1", "2.1"}:
        raise StackError(f"--ocpp-versions takes some of 1.6, 2.0.1, 2.1, got {','.join(config.ocpp_versions)!r}")
    if config.external_charge_points and config.chargers_via is not ChargersVia.OCPP:
        raise StackError("--external-charge-points needs --chargers-via ocpp")
    if config.dso_interface not in ("zenoh", "openadr3", "both"):
        raise StackError(f"--dso-interface must be zenoh, openadr3 or both, got {config.dso_interface!r}")
    if config.vtn_limits not in ("congestion", "grid") or config.vtn_republish_steps < 0:
        raise StackError(f"--vtn-limits takes congestion or grid (got {config.vtn_limits!r}), "
                         "--vtn-republish-steps a count >= 0")  # fmt: skip
    if config.vtn_base_kw < 0 or config.vtn_cut_kw < 0:
        raise StackError("--vtn-base-kw and --vtn-cut-kw must be >= 0 (0: derived from the site's chargers)")
