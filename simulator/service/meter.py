"""An emulated station's meter: the registers OCPP reports and, per transaction, the energy the simulator applied
(what the records are checked against)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Meter:
    energy_register_wh: float = 0.0
    """Energy.Active.Import.Register: energy into EVs at this port since it was installed [Wh]."""
    export_register_wh: float = 0.0
    """Energy.Active.Export.Register: energy out of EVs (V2G) [Wh]."""
    energy_kwh_by_transaction: dict[str, list[float]] = field(default_factory=dict)
    """Per transaction: [kWh charged, kWh discharged] as the simulator applied them (what the meter counts)."""
    last_energy_kwh: float = 0.0
    """The EV's battery energy at the latest report (what its SoC at departure follows from)."""

    def step(self, power_kw: float, step_h: float, transaction_id: str | None) -> None:
        """The last step's applied power into the registers and the transaction's own count."""
        charged, discharged = max(power_kw, 0.0) * step_h, max(-power_kw, 0.0) * step_h
        self.energy_register_wh += charged * 1000.0
        self.export_register_wh += discharged * 1000.0
        if transaction_id is not None:
            count = self.energy_kwh_by_transaction.setdefault(transaction_id, [0.0, 0.0])
            count[0] += charged
            count[1] += discharged


__all__ = ["Meter"]
