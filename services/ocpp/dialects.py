"""What each OCPP version can do and how this product speaks it, in one object per version that the CSMS and the
emulated station share (the ``ocpp`` package's per-version modules underneath): the subprotocol, the requests
and answers, the actions defined and handled, whether a profile may discharge, whether the EV states its needs,
the charging-profile bodies, the meter values a station sends and how the EV's needs read. Nothing outside this
module asks which version a connection speaks; it asks the connection's dialect what it can do.

- **OCPP 1.6J** (the installed base): Start/StopTransaction with ids the CSMS numbers, MeterValues with decimal
  strings, one schedule per profile, no EV needs, no discharge (a vendor's negative limit only where configured).
- **OCPP 2.0.1**: TransactionEvent with the station's own ids and seqNo, NotifyEVChargingNeeds, charging only.
- **OCPP 2.1**: as 2.0.1, plus bidirectional transfer as a ``CentralSetpoint`` and the SEND/CALLRESULTERROR
  message types.
"""

from __future__ import annotations

from datetime import datetime
from types import ModuleType
from typing import Any, ClassVar

from ocpp import v16, v21, v201
from ocpp.messages import MessageType
from ocpp.v16.enums import Action as Action16
from ocpp.v21.enums import Action as Action21
from ocpp.v201.enums import Action as Action201

from services.clock import ocpp_timestamp, parse_ocpp_timestamp

from .messages import EvNeeds

CALL_RESULT_ERROR = 5
"""OCPP 2.1 CALLRESULTERROR: an error about a CALLRESULT the other side sent; never answered."""
SEND = 6
"""OCPP 2.1 SEND: an unconfirmed message; never answered."""
BIDIRECTIONAL_TRANSFERS = frozenset({"AC_BPT", "AC_BPT_DER", "DC_BPT", "DC_ACDP_BPT"})
"""OCPP 2.1 energy transfer modes with bidirectional power transfer."""
DC_MAX_VOLTAGE_V = 500
"""The emulated EVs' DC link (OCPP needs a maximum current and voltage; the power limit is what matters here)."""
CORE_MESSAGE_TYPES = frozenset({MessageType.Call, MessageType.CallResult, MessageType.CallError})


def profile_watts(profile: dict[str, Any]) -> float:
    """The power a TxProfile sets [W] (a 2.1 setpoint or a limit; 2.x's list of schedules or 1.6's one)."""
    period = schedule_of(profile)["charging_schedule_period"][0]
    return float(period.get("setpoint", period.get("limit", 0.0)))


def schedule_of(profile: dict[str, Any]) -> dict[str, Any]:
    """A profile's (first) schedule: 2.x sends a list, 1.6 one."""
    schedule = profile["charging_schedule"]
    return schedule[0] if isinstance(schedule, list) else schedule


class Dialect:
    """One OCPP version as this product speaks it, for both sides of the wire."""

    subprotocol: ClassVar[str]
    """Sec-WebSocket-Protocol, ``ocpp2.1``."""
    name: ClassVar[str]
    """The version as the ``ocpp`` package and ``--ocpp-versions`` name it, ``2.1``."""
    calls: ClassVar[ModuleType]
    results: ClassVar[ModuleType]
    actions: ClassVar[frozenset[str]]
    """Every action the version defines: one the CSMS does not handle is NotImplemented, any other NotSupported."""
    handled: ClassVar[frozenset[str]]
    """The requests a charge point may send the CSMS (each has a handler; a test checks they agree)."""
    message_types: ClassVar[frozenset[int]] = CORE_MESSAGE_TYPES
    can_discharge: ClassVar[bool] = False
    """A profile may discharge the EV (2.1's setpoint; for 1.6 a vendor convention the CSMS may enable)."""
    states_needs: ClassVar[bool] = False
    """The EV states departure, energy and limits (NotifyEVChargingNeeds)."""
    has_device_model: ClassVar[bool] = False
    """The station answers GetVariables (its EVSE's rating)."""
    no_discharge_reason: ClassVar[str] = "not_bidirectional"
    """The reason counted when a discharge setpoint is sent as 0 W."""

    def __repr__(self) -> str:
        return f"<OCPP {self.name}>"

    # -- the CSMS's requests -------------------------------------------------------------------------------------

    def charging_profile(
        self, *, profile_id: int, transaction_id: str, watts: float, bidirectional: bool, start: datetime,
        seconds: int,
    ) -> dict[str, Any]:  # fmt: skip
        """A TxProfile of one absolute period of ``watts`` from ``start`` for ``seconds``."""
        schedule = {
            "id": profile_id,
            "start_schedule": ocpp_timestamp(start),
            "duration": seconds,
            "charging_rate_unit": "W",
            "charging_schedule_period": [self.period(watts, bidirectional=bidirectional)],
        }
        return {
            "id": profile_id,
            "stack_level": 0,
            "charging_profile_purpose": "TxProfile",
            "charging_profile_kind": "Absolute",
            "transaction_id": transaction_id,
            "charging_schedule": [schedule],
        }

    def period(self, watts: float, *, bidirectional: bool) -> dict[str, Any]:
        """A profile's one period: a limit in W (a negative limit only where discharge was enabled)."""
        return {"start_period": 0, "limit": watts}

    def set_charging_profile(self, profile: dict[str, Any]) -> Any:
        """The SetChargingProfile request carrying ``profile`` (EVSE 1)."""
        return self.calls.SetChargingProfile(evse_id=1, charging_profile=profile)

    def rating_query(self) -> Any:
        """The request for the EVSE's power rating (device model ``EVSE.Power``, MaxSet, W), None without one."""
        return None

    def read_needs(self, needs: dict[str, Any]) -> EvNeeds:
        """An EV's stated needs, in the units the product uses."""
        return EvNeeds()

    # -- the station's requests and answers ----------------------------------------------------------------------

    def boot(self, *, vendor: str, model: str) -> Any:
        """A station's BootNotification at power-up."""
        return self.calls.BootNotification(charging_station={"model": model, "vendor_name": vendor}, reason="PowerUp")

    def status(self, now: datetime, state: str) -> Any:
        """A connector's status: ``Available``, ``Preparing`` (an EV plugged in) or ``Occupied`` (charging)."""
        connector_status = "Available" if state == "Available" else "Occupied"
        return self.calls.StatusNotification(
            timestamp=ocpp_timestamp(now), connector_status=connector_status, evse_id=1, connector_id=1
        )

    def authorize(self, token: str) -> Any:
        """An Authorize of a driver's card (ISO 14443)."""
        return self.calls.Authorize(id_token={"id_token": token, "type": "ISO14443"})

    def meter_value(
        self, now: datetime, *, power_kw: float, import_wh: float, export_wh: float, soc_pct: float
    ) -> list[dict[str, Any]]:
        """One meter value: power both ways, both registers and the SoC (2.x: numbers with their unit)."""
        watts = {"unit_of_measure": {"unit": "W"}}
        samples = [
            {"value": max(power_kw, 0.0) * 1000.0, "measurand": "Power.Active.Import", **watts},
            {"value": max(-power_kw, 0.0) * 1000.0, "measurand": "Power.Active.Export", **watts},
            {"value": import_wh, "measurand": "Energy.Active.Import.Register"},
            {"value": export_wh, "measurand": "Energy.Active.Export.Register"},
            {"value": soc_pct, "measurand": "SoC", "unit_of_measure": {"unit": "Percent"}},
        ]
        return [{"timestamp": ocpp_timestamp(now), "sampled_value": samples}]

    def set_charging_profile_result(self, accepted: bool) -> Any:
        """A station's answer to SetChargingProfile."""
        return self.results.SetChargingProfile(status="Accepted" if accepted else "Rejected")


class TransactionEvents(Dialect):
    """OCPP 2.x: the station names its transactions and reports them as TransactionEvents; the EV states its
    needs; the station has a device model."""

    handled = frozenset({"BootNotification", "Heartbeat", "StatusNotification", "Authorize", "TransactionEvent",
                         "MeterValues", "NotifyEVChargingNeeds"})  # fmt: skip
    states_needs = True
    has_device_model = True

    def rating_query(self) -> Any:
        """GetVariables of EVSE 1's ``Power`` (MaxSet)."""
        query = {"component": {"name": "EVSE", "evse": {"id": 1}}, "variable": {"name": "Power"},
                 "attribute_type": "MaxSet"}  # fmt: skip
        return self.calls.GetVariables(get_variable_data=[query])

    def read_needs(self, needs: dict[str, Any]) -> EvNeeds:
        """Departure, requested energy, battery capacity and the EV's power limits (2.0.1 AC/DC parameters, 2.1
        V2X parameters; the boundary has bounded every number). The charging limit: the V2X power, else the DC
        power, else AC current x voltage (one phase's reading; OCPP's AC parameters do not say how many phases)."""
        v2x = needs.get("v2x_charging_parameters") or {}
        dc = needs.get("dc_charging_parameters") or {}
        ac = needs.get("ac_charging_parameters") or {}
        max_charge_w = v2x.get("max_charge_power", dc.get("ev_max_power"))
        if max_charge_w is None and ac.get("ev_max_current") is not None and ac.get("ev_max_voltage") is not None:
            max_charge_w = float(ac["ev_max_current"]) * float(ac["ev_max_voltage"])
        transfers = {needs.get("requested_energy_transfer", "")} | set(needs.get("available_energy_transfer") or [])
        offered = bool(transfers & BIDIRECTIONAL_TRANSFERS) or float(v2x.get("max_discharge_power", 0)) > 0
        amount = dc.get("energy_amount", ac.get("energy_amount"))
        departure = needs.get("departure_time")
        return EvNeeds(
            departure=parse_ocpp_timestamp(departure) if departure else None,
            energy_amount_kwh=_kilo(amount),
            capacity_kwh=_kilo(dc.get("ev_energy_capacity")),
            max_charge_kw=_kilo(max_charge_w),
            max_discharge_kw=_kilo(v2x.get("max_discharge_power")),
            bidirectional=self.can_discharge and offered,
        )

    def transaction_event(
        self, kind: str, trigger: str, now: datetime, *, seq_no: int, transaction_id: str,
        meter: list[dict[str, Any]], id_token: str | None = None,
    ) -> Any:  # fmt: skip
        """A TransactionEvent of the station's transaction on EVSE 1 (an EV leaving ends it: EVDisconnected)."""
        info: dict[str, Any] = {"transaction_id": transaction_id}
        if kind == "Ended":
            info["stopped_reason"] = "EVDisconnected"
        return self.calls.TransactionEvent(
            event_type=kind,
            timestamp=ocpp_timestamp(now),
            trigger_reason=trigger,
            seq_no=seq_no,
            transaction_info=info,
            meter_value=meter,
            evse={"id": 1, "connector_id": 1},
            id_token=None if id_token is None else {"id_token": id_token, "type": "ISO14443"},
        )

    def charging_needs(
        self, *, departure: datetime, wanted_wh: float, capacity_kwh: float, energy_kwh: float,
        max_charge_kw: float, max_discharge_kw: float,
    ) -> Any:  # fmt: skip
        """An EV's NotifyEVChargingNeeds (DC parameters; 2.1 adds bidirectional transfer and V2X limits)."""
        dc = {
            "ev_max_current": round(max_charge_kw * 1000.0 / DC_MAX_VOLTAGE_V),
            "ev_max_voltage": DC_MAX_VOLTAGE_V,
            "ev_max_power": round(max_charge_kw * 1000.0),
            "ev_energy_capacity": round(capacity_kwh * 1000.0),
            "energy_amount": round(wanted_wh),
            "state_of_charge": round(100.0 * energy_kwh / capacity_kwh),
        }
        needs: dict[str, Any] = {"requested_energy_transfer": "DC", "departure_time": ocpp_timestamp(departure)}
        needs |= self.bidirectional_needs(max_charge_kw=max_charge_kw, max_discharge_kw=max_discharge_kw)
        return self.calls.NotifyEVChargingNeeds(evse_id=1, charging_needs=needs | {"dc_charging_parameters": dc})

    def bidirectional_needs(self, *, max_charge_kw: float, max_discharge_kw: float) -> dict[str, Any]:
        """What a station adds to the EV's needs for bidirectional transfer (nothing before 2.1)."""
        return {}

    def get_variables_result(self, results: list[dict[str, Any]]) -> Any:
        """A station's answer to GetVariables."""
        return self.results.GetVariables(get_variable_result=results)


class Ocpp201(TransactionEvents):
    """OCPP 2.0.1: charging only."""

    subprotocol, name = "ocpp2.0.1", "2.0.1"
    calls, results = v201.call, v201.call_result
    actions = frozenset(a.value for a in Action201)
    no_discharge_reason = "ocpp2.0.1_no_discharge"


class Ocpp21(TransactionEvents):
    """OCPP 2.1: bidirectional power transfer as a central setpoint."""

    subprotocol, name = "ocpp2.1", "2.1"
    calls, results = v21.call, v21.call_result
    actions = frozenset(a.value for a in Action21)
    message_types = CORE_MESSAGE_TYPES | {CALL_RESULT_ERROR, SEND}
    can_discharge = True

    def period(self, watts: float, *, bidirectional: bool) -> dict[str, Any]:
        """A setpoint to an EV that offered bidirectional transfer, else a charging-only limit."""
        if bidirectional:
            return {"start_period": 0, "setpoint": watts, "operation_mode": "CentralSetpoint"}
        return {"start_period": 0, "limit": watts, "operation_mode": "ChargingOnly"}

    def bidirectional_needs(self, *, max_charge_kw: float, max_discharge_kw: float) -> dict[str, Any]:
        """DC bidirectional transfer with the EV's V2X power limits."""
        return {
            "requested_energy_transfer": "DC_BPT",
            "available_energy_transfer": ["DC", "DC_BPT"],
            "control_mode": "ScheduledControl",
            "v2x_charging_parameters": {
                "max_charge_power": max_charge_kw * 1000.0,
                "max_discharge_power": max_discharge_kw * 1000.0,
            },
        }


class Ocpp16(Dialect):
    """OCPP 1.6J: the CSMS numbers the transactions (Start/StopTransaction), meter values are decimal strings with
    the unit on the sample, a profile has one schedule and an integer transaction id."""

    subprotocol, name = "ocpp1.6", "1.6"
    calls, results = v16.call, v16.call_result
    actions = frozenset(a.value for a in Action16)
    handled = frozenset({"BootNotification", "Heartbeat", "StatusNotification", "Authorize", "StartTransaction",
                         "StopTransaction", "MeterValues"})  # fmt: skip
    no_discharge_reason = "ocpp1.6_no_discharge"

    def charging_profile(
        self, *, profile_id: int, transaction_id: str, watts: float, bidirectional: bool, start: datetime,
        seconds: int,
    ) -> dict[str, Any]:  # fmt: skip
        """1.6: one schedule, an integer transaction id, ``chargingProfileId``."""
        return {
            "charging_profile_id": profile_id,
            "transaction_id": int(transaction_id),
            "stack_level": 0,
            "charging_profile_purpose": "TxProfile",
            "charging_profile_kind": "Absolute",
            "charging_schedule": {
                "start_schedule": ocpp_timestamp(start),
                "duration": seconds,
                "charging_rate_unit": "W",
                "charging_schedule_period": [self.period(watts, bidirectional=bidirectional)],
            },
        }

    def set_charging_profile(self, profile: dict[str, Any]) -> Any:
        """1.6: ``csChargingProfiles`` on connector 1."""
        return v16.call.SetChargingProfile(connector_id=1, cs_charging_profiles=profile)

    def boot(self, *, vendor: str, model: str) -> Any:
        """1.6: vendor and model at the top level."""
        return v16.call.BootNotification(charge_point_vendor=vendor, charge_point_model=model)

    def status(self, now: datetime, state: str) -> Any:
        """1.6's connector states: Available, Preparing, Charging."""
        status = {"Occupied": "Charging"}.get(state, state)
        return v16.call.StatusNotification(
            connector_id=1, error_code="NoError", status=status, timestamp=ocpp_timestamp(now)
        )

    def authorize(self, token: str) -> Any:
        """1.6: an ``idTag``."""
        return v16.call.Authorize(id_tag=token)

    def meter_value(
        self, now: datetime, *, power_kw: float, import_wh: float, export_wh: float, soc_pct: float
    ) -> list[dict[str, Any]]:
        """1.6: decimal strings, the unit on the sample; import only (1.6 stations here do not discharge)."""
        samples = [
            {"value": f"{max(power_kw, 0.0) * 1000.0:.1f}", "measurand": "Power.Active.Import", "unit": "W"},
            {"value": f"{import_wh:.1f}", "measurand": "Energy.Active.Import.Register", "unit": "Wh"},
            {"value": f"{soc_pct:.6f}", "measurand": "SoC", "unit": "Percent"},
        ]
        return [{"timestamp": ocpp_timestamp(now), "sampled_value": samples}]

    def start_transaction(self, now: datetime, register_wh: float, tag: str) -> Any:
        """A StartTransaction on connector 1 with the import register (whole Wh)."""
        return v16.call.StartTransaction(connector_id=1, id_tag=tag, meter_start=round(register_wh),
                                         timestamp=ocpp_timestamp(now))  # fmt: skip

    def stop_transaction(self, transaction_id: str, now: datetime, register_wh: float, tag: str) -> Any:
        """A StopTransaction as the EV leaves (the CSMS's integer id, the register in whole Wh)."""
        return v16.call.StopTransaction(
            meter_stop=round(register_wh), timestamp=ocpp_timestamp(now), transaction_id=int(transaction_id),
            reason="EVDisconnected", id_tag=tag,
        )  # fmt: skip

    def meter_values(self, transaction_id: str, meter_value: list[dict[str, Any]]) -> Any:
        """MeterValues of the running transaction on connector 1."""
        return v16.call.MeterValues(connector_id=1, meter_value=meter_value, transaction_id=int(transaction_id))

    @staticmethod
    def register_reading(timestamp: str, register_wh: float) -> list[dict[str, Any]]:
        """A meterStart/meterStop as the meter value it is (the import register, Wh)."""
        sample = {"value": str(register_wh), "measurand": "Energy.Active.Import.Register", "unit": "Wh"}
        return [{"timestamp": timestamp, "sampled_value": [sample]}]


def _kilo(value: Any) -> float | None:
    return None if value is None else float(value) / 1000.0


DIALECTS: dict[str, Dialect] = {d.subprotocol: d for d in (Ocpp21(), Ocpp201(), Ocpp16())}
"""Every dialect by subprotocol, in the CSMS's order of preference."""
SUBPROTOCOLS = tuple(DIALECTS)
"""Offered in order of preference; the charge point picks (OCPP-J: Sec-WebSocket-Protocol)."""
VERSIONS: dict[str, Dialect] = {d.name: d for d in reversed(DIALECTS.values())}
"""``--ocpp-versions`` names (``1.6``, ``2.0.1``, ``2.1``) -> dialects."""

__all__ = [
    "BIDIRECTIONAL_TRANSFERS",
    "CALL_RESULT_ERROR",
    "DIALECTS",
    "SEND",
    "SUBPROTOCOLS",
    "VERSIONS",
    "Dialect",
    "Ocpp16",
    "Ocpp21",
    "Ocpp201",
    "TransactionEvents",
    "profile_watts",
    "schedule_of",
]
