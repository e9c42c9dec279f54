"""Transactions: the sessions at the site's ports, from the version-neutral events each dialect's handlers emit
(`services.ocpp.messages`: started, updated, ended, a meter reading, the EV's needs), and back from the records
after a restart. OCPP 2.x block E (and J, meter values), 1.6 Start/StopTransaction."""

from __future__ import annotations

from typing import Any

from services.ocpp.messages import EvNeeds, MeterReading, TransactionEvent

from .authorization import Authorization
from .site import SiteState
from .state import SESSION_COLUMNS, EVSession, Port, TransactionNumbers


class Transactions:
    def __init__(
        self, state: SiteState, authorization: Authorization, numbers: TransactionNumbers | None = None
    ) -> None:
        self.state, self.authorization = state, authorization
        self.numbers = numbers or TransactionNumbers()
        """Where OCPP 1.6 transaction ids come from (shared by the gateways of one CSMS)."""
        self.ended: set[tuple[str, str]] = set()
        """(charge point, transaction) that ended in this run: a late event of one is recorded, never a new
        session."""
        self.owners: dict[str, str] = {}
        """Transaction id -> the charge point whose it is (every transaction of this run and those restored): an
        event another station sends about it is refused at the boundary (`owner_of`)."""

    def event(self, port: Port, event: TransactionEvent) -> str | None:
        """Start, update or end the port's session; returns the idToken's status when the event carried one.

        The agent sees a session (it arrives, it is steered) only once an accepted idToken authorized it; until
        then, and after a Blocked or Invalid token, the gateway holds it at 0 W. An event the CSMS has seen
        already (same transaction, seqNo not above the last) changes nothing: a station resending what it queued
        offline counts no energy twice. An event of a transaction that ended before (a late offline one) is
        recorded, not reopened."""
        session = port.session
        current = session if session is not None and session.transaction_id == event.transaction_id else None
        if event.seq_no is not None:
            self.state.ledger.event(port, event)
            seen = current is not None and current.last_seq_no is not None and event.seq_no <= current.last_seq_no
            late = current is None and (port.cp_id, event.transaction_id) in self.ended
            if seen or late:  # recorded; the session stays
                result = "repeated" if seen else "after_end"
                self.state.counts.requests[(port.cp_id, "TransactionEvent", result)] += 1
                return self._status(port, event)
        if event.kind == "Ended":
            if current is not None:
                self._end(port, current, event)
            return self._status(port, event)
        if current is None:
            current = self._start(port, event)
        status = None
        if event.id_token is not None:
            status = self.authorization.authorize(port, event.id_token)
            current.id_token = event.id_token
            if status == "Accepted" and not current.authorized:
                current.authorized, port.arrived = True, True
            elif status != "Accepted" and current.authorized:  # revoked mid-session: the agent sees it leave
                current.authorized, port.departed = False, True
        if event.meter is not None:
            self.meter(port, current, event.meter)
        if event.seq_no is not None:
            current.last_seq_no = event.seq_no
        self.state.ledger.transaction(port, current, event.timestamp)
        return status

    def _status(self, port: Port, event: TransactionEvent) -> str | None:
        return None if event.id_token is None else self.authorization.authorize(port, event.id_token)

    def _start(self, port: Port, event: TransactionEvent) -> EVSession:
        """A new session at the port; one that never ended is closed as ``Replaced`` (the agent sees it leave)."""
        previous = port.session
        if previous is not None:
            port.departed = port.departed or previous.authorized
            previous.ended, previous.stop_reason = event.timestamp, "Replaced"
            self.state.ledger.transaction(port, previous, event.timestamp)
        session = EVSession(event.transaction_id, energy_kwh=self.state.ev.min_energy_kwh, started=event.timestamp)
        port.session = session
        self.owners.setdefault(event.transaction_id, port.cp_id)
        return session

    def _end(self, port: Port, session: EVSession, event: TransactionEvent) -> None:
        if event.meter is not None:
            self.meter(port, session, event.meter)
        session.ended, session.last_seq_no = event.timestamp, event.seq_no
        session.stop_reason = event.stop_reason or "Other"
        self.state.ledger.transaction(port, session, event.timestamp)
        self.ended.add((port.cp_id, event.transaction_id))
        port.session, port.departed = None, session.authorized
        port.bidirectional = False

    def meter(self, port: Port, session: EVSession, reading: MeterReading) -> None:
        """A meter reading into the session: SoC into battery energy (of the capacity the EV announced, else the
        site's EV), the registers (the first of a transaction kept as its start), the reported power."""
        if reading.soc_pct is not None:
            session.soc_pct = reading.soc_pct
            session.soc_start_pct = reading.soc_pct if session.soc_start_pct is None else session.soc_start_pct
            session.energy_kwh = reading.soc_pct / 100.0 * (session.capacity_kwh or self.state.ev.capacity_kwh)
        if reading.import_wh is not None:
            session.import_wh = reading.import_wh
            session.import_start_wh = reading.import_wh if session.import_start_wh is None else session.import_start_wh
        if reading.export_wh is not None:
            session.export_wh = reading.export_wh
            session.export_start_wh = reading.export_wh if session.export_start_wh is None else session.export_start_wh
        if reading.power_kw is not None:
            session.power_kw = reading.power_kw
        self.state.ledger.meter(port, session, reading.timestamps)

    def needs(self, port: Port, needs: EvNeeds) -> None:
        """Departure, requested energy, battery capacity and the EV's power limits, as the EV stated them."""
        session = port.session
        if session is None:
            return
        port.bidirectional = needs.bidirectional
        for name in ("departure", "max_charge_kw", "max_discharge_kw", "energy_amount_kwh", "capacity_kwh"):
            value = getattr(needs, name)
            if value is not None:
                setattr(session, name, value)
        if needs.capacity_kwh is not None and session.soc_pct is not None:
            session.energy_kwh = session.soc_pct / 100.0 * needs.capacity_kwh  # the SoC came first: its energy again

    def restore(self, rows: list[dict[str, Any]]) -> int:
        """The open transactions a previous run recorded, back at their ports (a restarted CSMS steers the
        sessions it had: the station reconnects and reports on, the agent sees no EV leave); returns how many."""
        restored = 0
        for row in rows:
            port = self.state.by_id.get(row["charge_point_id"])
            if port is None or port.session is not None:
                continue
            session = EVSession(row["transaction_id"], energy_kwh=self.state.ev.min_energy_kwh,
                                **{field: row[column] for field, column in SESSION_COLUMNS.items()})  # fmt: skip
            session.authorized = bool(session.authorized)
            port.session, port.bidirectional = session, bool(row["bidirectional"])
            if session.import_wh is not None:
                self.state.plausibility.accept_register(session.transaction_id, float(session.import_wh),
                                                        charge_point=port.cp_id)  # fmt: skip
            self.owners[session.transaction_id] = port.cp_id
            if session.transaction_id.isdigit():
                self.numbers.seen(int(session.transaction_id))
            restored += 1
        return restored

    def owner_of(self, transaction_id: str | None) -> str | None:
        """The charge point a transaction belongs to (None: a transaction this CSMS does not know yet)."""
        return None if transaction_id is None else self.owners.get(transaction_id)

    def next_number(self) -> int:
        """A fresh OCPP 1.6 transaction id."""
        return self.numbers.next()


__all__ = ["Transactions"]
