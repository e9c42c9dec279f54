"""The OCPP requests a charge point sends, one handler class per version on the ``ocpp`` library's per-version
``ChargePoint``: each reads its version's payload through the connection's dialect into the version-neutral
messages (`services.ocpp.messages`) and hands them to the functional blocks of its site's `Gateway`.

Frames reach these handlers through the library's public ``route_message`` only after the connection has
screened them (`cpo_agent.csms.connection`), so the handlers skip the library's schema validation."""

from __future__ import annotations

import logging
from typing import Any

from ocpp import v16, v21, v201
from ocpp.routing import after, on

from services.clock import ocpp_timestamp, parse_ocpp_timestamp
from services.ocpp.dialects import Dialect, Ocpp16
from services.ocpp.messages import MeterReading, TransactionEvent

from .blocks import Blocks
from .state import Port

log = logging.getLogger("csms")


class Handlers:
    """What every version's handlers share: the site's gateway, the port, the connection's dialect."""

    gateway: Blocks
    port: Port
    id: str
    dialect: Dialect

    def heartbeat(self) -> Any:
        return self.dialect.results.Heartbeat(current_time=ocpp_timestamp(self.gateway.state.clock.now()))

    def meter_values(self, meter_value: list[dict[str, Any]]) -> Any:
        reading = MeterReading.of(meter_value)
        self.gateway.provisioning.saw_stamps(self.port, reading.timestamps)
        if self.port.session is not None:
            self.gateway.transactions.meter(self.port, self.port.session, reading)
        return self.dialect.results.MeterValues()


class Csms2x(Handlers):
    """OCPP 2.0.1 and 2.1: boot, status, Authorize, TransactionEvent, MeterValues, NotifyEVChargingNeeds."""

    @on("BootNotification", skip_schema_validation=True)
    def on_boot_notification(self, charging_station: dict[str, Any], reason: str, **_: Any) -> Any:
        log.info("%s boots (%s, %s %s)", self.id, reason, charging_station.get("vendor_name"), self.dialect.name)
        return self.dialect.results.BootNotification(**self.gateway.provisioning.boot(self.port))

    @after("BootNotification")
    def after_boot_notification(self, **_: Any) -> Any:
        """Once the boot is answered: ask the station for its EVSE's rating (a coroutine the library runs on)."""
        connection = self.port.connection  # this handler, as the port holds it
        return None if connection is None else self.gateway.provisioning.read_rating(self.port, connection)

    @on("Heartbeat", skip_schema_validation=True)
    def on_heartbeat(self, **_: Any) -> Any:
        return self.heartbeat()

    @on("StatusNotification", skip_schema_validation=True)
    def on_status_notification(self, connector_status: str, timestamp: str, **_: Any) -> Any:
        self.gateway.provisioning.status(self.port, connector_status, parse_ocpp_timestamp(timestamp))
        return self.dialect.results.StatusNotification()

    @on("Authorize", skip_schema_validation=True)
    def on_authorize(self, id_token: dict[str, Any], **_: Any) -> Any:
        status = self.gateway.authorization.authorize(self.port, str(id_token.get("id_token", "")))
        return self.dialect.results.Authorize(id_token_info={"status": status})

    @on("TransactionEvent", skip_schema_validation=True)
    async def on_transaction_event(
        self,
        event_type: str,
        timestamp: str,
        transaction_info: dict[str, Any],
        meter_value: list[dict[str, Any]] | None = None,
        id_token: dict[str, Any] | None = None,
        seq_no: int | None = None,
        offline: bool = False,
        trigger_reason: str | None = None,
        **_: Any,
    ) -> Any:
        event = TransactionEvent(
            kind=event_type,  # type: ignore[arg-type]  # the schema allows only Started, Updated, Ended
            transaction_id=str(transaction_info["transaction_id"]),
            timestamp=parse_ocpp_timestamp(timestamp),
            meter=MeterReading.of(meter_value) if meter_value else None,
            id_token=str(id_token.get("id_token", "")) if id_token else None,
            seq_no=seq_no,
            offline=offline,
            trigger=trigger_reason,
            stop_reason=transaction_info.get("stopped_reason"),
        )
        if not offline:  # an event queued while offline carries the time it happened, not the station's now
            self.gateway.provisioning.saw_clock(self.port, event.timestamp)
        status = self.gateway.transactions.event(self.port, event)
        await self.gateway.state.ledger.durable()  # recorded before the station takes it as delivered
        return self.dialect.results.TransactionEvent(id_token_info={"status": status} if status else None)

    @on("MeterValues", skip_schema_validation=True)
    def on_meter_values(self, meter_value: list[dict[str, Any]], **_: Any) -> Any:
        return self.meter_values(meter_value)

    @on("NotifyEVChargingNeeds", skip_schema_validation=True)
    def on_notify_ev_charging_needs(self, charging_needs: dict[str, Any], **_: Any) -> Any:
        self.gateway.transactions.needs(self.port, self.dialect.read_needs(charging_needs))
        return self.dialect.results.NotifyEVChargingNeeds(status="Accepted")


class Csms201(Csms2x, v201.ChargePoint):
    """An OCPP 2.0.1 connection."""


class Csms21(Csms2x, v21.ChargePoint):
    """An OCPP 2.1 connection."""


class Csms16Handlers(Handlers):
    """The OCPP 1.6J requests, the installed base: boot, status, Authorize, Start/StopTransaction, MeterValues.
    The CSMS numbers 1.6 transactions itself; 1.6 announces no EV limits and no departure."""

    @on("BootNotification", skip_schema_validation=True)
    def on_boot_notification(self, charge_point_vendor: str, charge_point_model: str, **_: Any) -> Any:
        log.info("%s boots (%s %s, ocpp1.6)", self.id, charge_point_vendor, charge_point_model)
        return v16.call_result.BootNotification(**self.gateway.provisioning.boot(self.port))

    @on("Heartbeat", skip_schema_validation=True)
    def on_heartbeat(self, **_: Any) -> Any:
        return self.heartbeat()

    @on("StatusNotification", skip_schema_validation=True)
    def on_status_notification(self, status: str, timestamp: str | None = None, **_: Any) -> Any:
        moment = parse_ocpp_timestamp(timestamp) if timestamp else None
        self.gateway.provisioning.status(self.port, status, moment)
        return v16.call_result.StatusNotification()

    @on("Authorize", skip_schema_validation=True)
    def on_authorize(self, id_tag: str, **_: Any) -> Any:
        return v16.call_result.Authorize(
            id_tag_info={"status": self.gateway.authorization.authorize(self.port, id_tag)}
        )

    @on("StartTransaction", skip_schema_validation=True)
    async def on_start_transaction(self, id_tag: str, timestamp: str, meter_start: int, **_: Any) -> Any:
        moment = parse_ocpp_timestamp(timestamp)
        self.gateway.provisioning.saw_clock(self.port, moment)
        number = self.gateway.transactions.next_number()
        self.port.bidirectional = self.gateway.ocpp16_discharge
        reading = MeterReading.of(Ocpp16.register_reading(timestamp, meter_start))
        event = TransactionEvent("Started", str(number), moment, meter=reading, id_token=id_tag)
        status = self.gateway.transactions.event(self.port, event)
        self.gateway.state.plausibility.accept_register(str(number), float(meter_start), charge_point=self.port.cp_id)
        await self.gateway.state.ledger.durable()
        return v16.call_result.StartTransaction(transaction_id=number, id_tag_info={"status": status})

    @on("StopTransaction", skip_schema_validation=True)
    async def on_stop_transaction(
        self, transaction_id: int, timestamp: str, meter_stop: int, reason: str | None = None, **_: Any
    ) -> Any:
        moment = parse_ocpp_timestamp(timestamp)
        self.gateway.provisioning.saw_clock(self.port, moment)
        reading = MeterReading.of(Ocpp16.register_reading(timestamp, meter_stop))
        event = TransactionEvent("Ended", str(transaction_id), moment, meter=reading, stop_reason=reason or "Local")
        self.gateway.transactions.event(self.port, event)
        self.gateway.state.plausibility.accept_register(str(transaction_id), None, ended=True,
                                                        charge_point=self.port.cp_id)  # fmt: skip
        await self.gateway.state.ledger.durable()
        return v16.call_result.StopTransaction()

    @on("MeterValues", skip_schema_validation=True)
    def on_meter_values(self, meter_value: list[dict[str, Any]], **_: Any) -> Any:
        return self.meter_values(meter_value)


class Csms16(Csms16Handlers, v16.ChargePoint):
    """An OCPP 1.6J connection (security profile 2 as for 2.x: wss://, basic auth)."""


CsmsChargePoint = Csms201 | Csms21 | Csms16
HANDLERS: dict[str, type[Csms201] | type[Csms21] | type[Csms16]] = {
    "ocpp2.0.1": Csms201,
    "ocpp2.1": Csms21,
    "ocpp1.6": Csms16,
}
"""The handler class of each subprotocol (`services.ocpp.dialects.DIALECTS` names the same ones)."""

__all__ = ["HANDLERS", "Csms16", "Csms21", "Csms201", "CsmsChargePoint"]
