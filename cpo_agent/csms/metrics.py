"""The gateway's Prometheus metrics, read from its `Counts` at scrape time."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from services.records import RecordWriter
from services.records.metrics import RecordsCollector

from .gateway import Counts, Gateway


def counter(name: str, documentation: str, labels: list[str], counts: Mapping[Any, int]) -> CounterMetricFamily:
    """One counter family from a Counter keyed by a label value or a tuple of them (in ``labels`` order)."""
    family = CounterMetricFamily(name, documentation, labels=labels)
    for key, n in sorted(counts.items()):
        family.add_metric(list(key) if isinstance(key, tuple) else [key], n)
    return family


@dataclass(frozen=True)
class SiteMetrics:
    """What one site's metrics are read from: its gateway and its zenoh bridge's tallies."""

    site: str
    gateway: Gateway
    steer_seconds: Sequence[float]
    rejected: Mapping[str, int]


def per_site(name: str, documentation: str, labels: list[str], counts: Sequence[tuple[str, Mapping[Any, int]]]) -> Any:
    """One counter family over every site's Counter, the label ``site`` first."""
    family = CounterMetricFamily(name, documentation, labels=["site", *labels])
    for site, by_key in counts:
        for key, n in sorted(by_key.items()):
            family.add_metric([site, *(list(key) if isinstance(key, tuple) else [key])], n)
    return family


class GatewayCollector:
    """v2g_ocpp_* metrics of every site the CSMS serves, each series labelled by its ``site`` (refusals before a
    site is known, by a CSMS of many sites: ``site=""``)."""

    def __init__(self, sites: Sequence[SiteMetrics], unplaced: Counts | None = None) -> None:
        self.sites, self.unplaced = list(sites), unplaced

    def collect(self) -> Iterator[Any]:
        counts = [(s.site, s.gateway.counts) for s in self.sites]
        yield per_site(
            "v2g_ocpp_requests",
            "OCPP requests either way by charge point, action and result.",
            ["charge_point", "action", "result"],
            [(site, c.requests) for site, c in counts],
        )
        refused = [(site, c.refused) for site, c in counts] + ([("", self.unplaced.refused)] if self.unplaced else [])
        yield per_site("v2g_ocpp_refused_connections", "Connections refused by reason.", ["reason"], refused)
        for name, documentation, labels, attribute in (
            ("v2g_ocpp_profile_failures", "SetChargingProfile not accepted, by charge point and reason.",
             ["charge_point", "reason"], "profile_failures"),
            ("v2g_ocpp_discharge_clipped", "Discharge setpoints sent as 0 W, by charge point and reason.",
             ["charge_point", "reason"], "clipped"),
            ("v2g_ocpp_setpoints_limited",
             "Setpoints cut to the EVSE's rating or the EV's announced limit, by charge point and limit.",
             ["charge_point", "limit"], "limited"),
            ("v2g_ocpp_malformed_frames", "Frames answered with a CALLERROR, by charge point and error code.",
             ["charge_point", "code"], "malformed"),
            ("v2g_ocpp_rejected_frames",
             "Frames refused at the charge-point boundary or dropped by the rate limit, by charge point and reason.",
             ["charge_point", "reason"], "rejected"),
            ("v2g_ocpp_closed_connections", "Connections the gateway closed, by charge point and reason.",
             ["charge_point", "reason"], "closed"),
            ("v2g_ocpp_late_profiles", "A step's profiles not sent because the station's clock had passed the step "
             "(a re-decision that crossed its next report), by charge point.", ["charge_point"], "late_profiles"),
        ):  # fmt: skip
            yield per_site(name, documentation, labels, [(site, getattr(c, attribute)) for site, c in counts])
        yield per_site(
            "v2g_rejected_messages", "Zenoh messages rejected per reason.", ["reason"],
            [(s.site, s.rejected) for s in self.sites],
        )  # fmt: skip
        connected = GaugeMetricFamily(
            "v2g_ocpp_connected_charge_points", "Charge points connected now.", labels=["site"]
        )
        per_port = GaugeMetricFamily(
            "v2g_ocpp_charge_point_connected", "1 while the charge point is connected.", labels=["site", "charge_point"]
        )
        sessions = GaugeMetricFamily("v2g_ocpp_ev_sessions", "EV sessions the gateway holds now.", labels=["site"])
        steer = HistogramMetricFamily(
            "v2g_ocpp_steer_seconds", "From setpoints received to every SetChargingProfile answered.", labels=["site"]
        )
        bounds = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
        for s in self.sites:
            ports = s.gateway.ports.values()
            connected.add_metric([s.site], sum(p.connection is not None for p in ports))
            for port in sorted(ports, key=lambda p: p.entry.charger_id):
                per_port.add_metric([s.site, port.entry.charge_point_id], float(port.connection is not None))
            sessions.add_metric([s.site], sum(p.session is not None for p in ports))
            buckets = [(str(b), sum(t <= b for t in s.steer_seconds)) for b in bounds]
            buckets.append(("+Inf", len(s.steer_seconds)))
            steer.add_metric([s.site], buckets, sum_value=sum(s.steer_seconds))
        yield connected
        yield per_port
        yield sessions
        yield steer


def registry_for(
    sites: Sequence[SiteMetrics], records: RecordWriter | None = None, *, unplaced: Counts | None = None
) -> CollectorRegistry:
    """The CSMS's registry: every site's gateway metrics (``unplaced``: the refusals a CSMS of many sites could
    not put to a site), and the records writer's."""
    registry = CollectorRegistry()
    registry.register(GatewayCollector(sites, unplaced))
    if records is not None:
        registry.register(RecordsCollector(records))
    return registry
