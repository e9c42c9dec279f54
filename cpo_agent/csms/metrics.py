"""The gateway's Prometheus metrics, read from its `Counts` at scrape time."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from services.records import RecordWriter
from services.records.metrics import RecordsCollector

from .gateway import Gateway


def counter(name: str, documentation: str, labels: list[str], counts: Mapping[Any, int]) -> CounterMetricFamily:
    """One counter family from a Counter keyed by a label value or a tuple of them (in ``labels`` order)."""
    family = CounterMetricFamily(name, documentation, labels=labels)
    for key, n in sorted(counts.items()):
        family.add_metric(list(key) if isinstance(key, tuple) else [key], n)
    return family


class GatewayCollector:
    """v2g_ocpp_* metrics of one gateway."""

    def __init__(self, gateway: Gateway, steer_seconds: Sequence[float], rejected: Mapping[str, int]) -> None:
        self.gateway, self.steer_seconds, self.rejected = gateway, steer_seconds, rejected

    def collect(self) -> Iterator[Any]:
        counts = self.gateway.counts
        yield counter(
            "v2g_ocpp_requests",
            "OCPP requests either way by charge point, action and result.",
            ["charge_point", "action", "result"],
            counts.requests,
        )
        yield counter("v2g_ocpp_refused_connections", "Connections refused by reason.", ["reason"], counts.refused)
        yield counter(
            "v2g_ocpp_profile_failures",
            "SetChargingProfile not accepted, by charge point and reason.",
            ["charge_point", "reason"],
            counts.profile_failures,
        )
        yield counter(
            "v2g_ocpp_discharge_clipped",
            "Discharge setpoints sent as 0 W, by charge point and reason.",
            ["charge_point", "reason"],
            counts.clipped,
        )
        yield counter(
            "v2g_ocpp_setpoints_limited",
            "Setpoints cut to the EVSE's rating or the EV's announced limit, by charge point and limit.",
            ["charge_point", "limit"],
            counts.limited,
        )
        yield counter(
            "v2g_ocpp_malformed_frames",
            "Frames answered with a CALLERROR, by charge point and error code.",
            ["charge_point", "code"],
            counts.malformed,
        )
        yield counter(
            "v2g_ocpp_rejected_frames",
            "Frames refused at the charge-point boundary or dropped by the rate limit, by charge point and reason.",
            ["charge_point", "reason"],
            counts.rejected,
        )
        yield counter(
            "v2g_ocpp_closed_connections",
            "Connections the gateway closed, by charge point and reason.",
            ["charge_point", "reason"],
            counts.closed,
        )
        yield counter("v2g_rejected_messages", "Zenoh messages rejected per reason.", ["reason"], self.rejected)
        ports = self.gateway.ports.values()
        connected = GaugeMetricFamily("v2g_ocpp_connected_charge_points", "Charge points connected now.")
        connected.add_metric([], sum(p.connection is not None for p in ports))
        yield connected
        per_port = GaugeMetricFamily(
            "v2g_ocpp_charge_point_connected", "1 while the charge point is connected.", labels=["charge_point"]
        )
        for port in sorted(ports, key=lambda p: p.entry.charger_id):
            per_port.add_metric([port.entry.charge_point_id], float(port.connection is not None))
        yield per_port
        sessions = GaugeMetricFamily("v2g_ocpp_ev_sessions", "EV sessions the gateway holds now.")
        sessions.add_metric([], sum(p.session is not None for p in ports))
        yield sessions
        bounds = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
        buckets = [(str(b), sum(s <= b for s in self.steer_seconds)) for b in bounds]
        buckets.append(("+Inf", len(self.steer_seconds)))
        steer = HistogramMetricFamily(
            "v2g_ocpp_steer_seconds", "From setpoints received to every SetChargingProfile answered."
        )
        steer.add_metric([], buckets, sum_value=sum(self.steer_seconds))
        yield steer


def registry_for(
    gateway: Gateway,
    steer_seconds: Sequence[float],
    rejected: Mapping[str, int],
    records: RecordWriter | None = None,
) -> CollectorRegistry:
    registry = CollectorRegistry()
    registry.register(GatewayCollector(gateway, steer_seconds, rejected))
    if records is not None:
        registry.register(RecordsCollector(records))
    return registry
