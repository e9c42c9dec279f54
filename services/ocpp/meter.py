"""One reader for OCPP meter values, whatever the version and whatever the key style: 2.x samples are numbers
with a ``unitOfMeasure`` (unit and power-of-ten multiplier), 1.6 samples are decimal strings with the unit on the
sample; the boundary reads the raw camelCase frame (`services.ocpp.plausibility`), the CSMS's handlers the
``ocpp`` library's snake_case arguments. Both read the same `Sample` and `MeterReading`."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from services.clock import parse_ocpp_timestamp

IMPORT_REGISTER = "Energy.Active.Import.Register"
"""OCPP's default measurand (a sample without one is the import register)."""
EXPORT_REGISTER = "Energy.Active.Export.Register"
REGISTERS = (IMPORT_REGISTER, EXPORT_REGISTER)
POWER_IMPORT, POWER_EXPORT = "Power.Active.Import", "Power.Active.Export"


def _get(mapping: Mapping[str, Any], camel: str, snake: str) -> Any:
    return mapping.get(camel, mapping.get(snake))


@dataclass(frozen=True)
class Sample:
    """One sampled value as sent: ``value`` unparsed (a number in 2.x, a decimal string in 1.6)."""

    measurand: str
    value: Any
    unit: str
    multiplier: int

    def number(self) -> float:
        """The value with its multiplier applied (`ValueError`/`TypeError` when it is not a number)."""
        return float(self.value) * 10.0**self.multiplier

    def watt_hours(self) -> float:
        """An energy register in Wh (``kWh`` converted)."""
        return self.number() * (1000.0 if self.unit == "kWh" else 1.0)

    def kilowatts(self) -> float:
        """A power in kW (``W`` unless the unit says ``kW``)."""
        return self.number() / (1.0 if self.unit == "kW" else 1000.0)


def readings(meter_value: Any) -> list[Mapping[str, Any]]:
    """The meter value objects of a report (anything that is not one is left out: the schema refused it)."""
    return [r for r in meter_value or [] if isinstance(r, Mapping)]


def samples(meter_value: Any) -> Iterator[Sample]:
    """Every sampled value of a list of meter values, in order."""
    for reading in readings(meter_value):
        for raw in _get(reading, "sampledValue", "sampled_value") or []:
            if not isinstance(raw, Mapping):
                continue
            unit = dict(_get(raw, "unitOfMeasure", "unit_of_measure") or {})
            yield Sample(
                measurand=str(raw.get("measurand", IMPORT_REGISTER)),
                value=raw.get("value"),
                unit=str(unit.get("unit", raw.get("unit", ""))),  # 1.6: the unit is on the sample itself
                multiplier=unit.get("multiplier", 0),
            )


@dataclass(frozen=True)
class MeterReading:
    """What one report's meter values say (None: not in the report); the boundary has bounded every number."""

    soc_pct: float | None = None
    import_wh: float | None = None
    """Energy.Active.Import.Register (the highest of the report) [Wh]."""
    export_wh: float | None = None
    """Energy.Active.Export.Register [Wh]."""
    import_kw: float | None = None
    export_kw: float | None = None
    timestamps: tuple[datetime, ...] = ()
    """The moments of the report's meter values (one records row each)."""

    @property
    def power_kw(self) -> float | None:
        """Active power, import positive (None when the report carried no power)."""
        if self.import_kw is None and self.export_kw is None:
            return None
        return (self.import_kw or 0.0) - (self.export_kw or 0.0)

    @classmethod
    def of(cls, meter_value: Any) -> MeterReading:
        """Read a list of meter values: the last value of each measurand wins (a register: the highest)."""
        found: dict[str, float] = {}
        for sample in samples(meter_value):
            if sample.measurand == "SoC":
                found["soc_pct"] = min(max(sample.number(), 0.0), 100.0)
            elif sample.measurand in REGISTERS:
                key = "import_wh" if sample.measurand == IMPORT_REGISTER else "export_wh"
                found[key] = max(sample.watt_hours(), found.get(key, float("-inf")))
            elif sample.measurand in (POWER_IMPORT, POWER_EXPORT):
                found["import_kw" if sample.measurand == POWER_IMPORT else "export_kw"] = sample.kilowatts()
        stamps = tuple(parse_ocpp_timestamp(r["timestamp"]) for r in readings(meter_value) if r.get("timestamp"))
        return cls(**found, timestamps=stamps)


__all__ = ["REGISTERS", "MeterReading", "Sample", "readings", "samples"]
