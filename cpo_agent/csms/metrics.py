"""The gateway's Prometheus metrics, read from its `Counts` at scrape time."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from .gateway import Gateway


class GatewayCollector:
    """v2g_ocpp_* metrics of one gateway."""

    def __init__(self, gateway: Gateway, steer_seconds: list[float], rejected: dict[str, int]) -> None:
        self.gateway, self.steer_seconds, self.rejected = gateway, steer_seconds, rejected

    def collect(self) -> Iterator[Any]:
        counts = self.gateway.counts
        requests = CounterMetricFamily(
            "v2g_ocpp_requests",
            "OCPP requests either way by charge point, action and result.",
            labels=["charge_point", "action", "result"],
        )
        for (cp, action, result), n in sorted(counts.requests.items()):
            requests.add_metric([cp, action, result], n)
        yield requests
        refused = CounterMetricFamily(
            "v2g_ocpp_refused_connections", "Connections refused by reason.", labels=["reason"]
        )
        for reason, n in sorted(counts.refused.items()):
            refused.add_metric([reason], n)
        yield refused
        failures = CounterMetricFamily(
            "v2g_ocpp_profile_failures",
            "SetChargingProfile not accepted, by charge point and reason.",
            labels=["charge_point", "reason"],
        )
        for (cp, reason), n in sorted(counts.profile_failures.items()):
            failures.add_metric([cp, reason], n)
        yield failures
        clipped = CounterMetricFamily(
            "v2g_ocpp_discharge_clipped",
            "Discharge setpoints sent as 0 W, by charge point and reason.",
            labels=["charge_point", "reason"],
        )
        for (cp, reason), n in sorted(counts.clipped.items()):
            clipped.add_metric([cp, reason], n)
        yield clipped
        malformed = CounterMetricFamily(
            "v2g_ocpp_malformed_frames",
            "Frames answered with a CALLERROR, by charge point and error code.",
            labels=["charge_point", "code"],
        )
        for (cp, code), n in sorted(counts.malformed.items()):
            malformed.add_metric([cp, code], n)
        yield malformed
        zenoh = CounterMetricFamily("v2g_rejected_messages", "Zenoh messages rejected per reason.", labels=["reason"])
        for reason, n in sorted(self.rejected.items()):
            zenoh.add_metric([reason], n)
        yield zenoh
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


def registry_for(gateway: Gateway, steer_seconds: list[float], rejected: dict[str, int]) -> CollectorRegistry:
    registry = CollectorRegistry()
    registry.register(GatewayCollector(gateway, steer_seconds, rejected))
    return registry
