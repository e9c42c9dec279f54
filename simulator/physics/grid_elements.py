"""What each pandapower element becomes in the importer (`simulator.physics.grids`, whose module doc states the
model): lines and two-winding transformers as pi-section terms in p.u., shunts as bus admittances, loads, static
generators and storage as constant-power injections per bus, and the elements the model cannot take named as
problems."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

UNSUPPORTED = {
    "trafo3w": "a three-winding transformer",
    "gen": "a voltage-controlled generator (PV bus)",
    "ward": "a ward equivalent",
    "xward": "an extended ward equivalent",
    "impedance": "an impedance element",
    "dcline": "a DC line",
    "tcsc": "a TCSC",
    "svc": "an SVC",
    "ssc": "an SSC",
    "motor": "a motor",
    "asymmetric_load": "an asymmetric load",
    "asymmetric_sgen": "an asymmetric static generator",
}
LOAD_DEPENDENCE = ("const_z_percent", "const_i_percent", "const_z_p_percent", "const_i_p_percent",
                    "const_z_q_percent", "const_i_q_percent")  # fmt: skip


def _open_ends(net: Any, kind: str) -> dict[int, set[int]]:
    """Branch index -> the buses at which an open switch of type ``kind`` (``"l"`` or ``"t"``) cuts it."""
    out: dict[int, set[int]] = {}
    if "switch" not in net or not len(net.switch):
        return out
    switches = net.switch
    for _, row in switches[(switches["et"] == kind) & ~switches["closed"].astype(bool)].iterrows():
        out.setdefault(int(row["element"]), set()).add(int(row["bus"]))
    return out


def branch_terms(
    net: Any, rep: dict[int, int], bus_name: dict[int, str], problems: list[str]
) -> tuple[list[dict[str, Any]], dict[int, complex]]:
    """Every in-service line and two-winding transformer whose buses are in service, as pi-section terms in p.u.
    on the system base (``z_pu``, ``y_from``, ``y_to``, ``ratio``) with its ratings [kA]; and the shunt at each bus
    of the branches an open switch cuts at one end (pandapower keeps such a branch, open at that end: a cable's
    charging or a transformer's magnetising current still flows)."""
    sn_mva = float(net.sn_mva)
    vn = net.bus["vn_kv"].astype(float)
    out: list[dict[str, Any]] = []
    open_lines, open_trafos = _open_ends(net, "l"), _open_ends(net, "t")
    for k, line in net.line.iterrows():
        a, b = int(line["from_bus"]), int(line["to_bus"])
        if not bool(line["in_service"]) or a not in rep or b not in rep:
            continue
        where = f"line {k} ({bus_name[a]} -> {bus_name[b]})"
        if vn[a] != vn[b]:
            problems.append(f"{where}: joins {vn[a]:g} kV and {vn[b]:g} kV buses (a transformer is needed)")
            continue
        parallel = float(line["parallel"])
        length = float(line["length_km"])
        z_base = vn[a] ** 2 / sn_mva
        r = float(line["r_ohm_per_km"]) * length / parallel / z_base
        x = float(line["x_ohm_per_km"]) * length / parallel / z_base
        if not (np.isfinite(r) and np.isfinite(x)) or (r == 0 and x == 0) or r < 0:
            problems.append(f"{where}: series impedance r={r:g}, x={x:g} p.u.; a zero-impedance branch is not "
                            "supported (join its buses with a bus-bus switch)")  # fmt: skip
            continue
        b_pu = 2 * float(net.f_hz) * np.pi * float(line["c_nf_per_km"]) * 1e-9 * z_base * length * parallel
        g_pu = float(line.get("g_us_per_km", 0.0) or 0.0) * 1e-6 * z_base * length * parallel
        rating = float(line["max_i_ka"]) * float(line["df"]) * parallel
        rating = rating if np.isfinite(rating) and rating > 0 else np.inf
        out.append(
            {
                "name": f"line {k}",
                "from": a,
                "to": b,
                "z_pu": complex(r, x),
                "y_from": complex(g_pu, b_pu) / 2,
                "y_to": complex(g_pu, b_pu) / 2,
                "ratio": 1.0,
                "rating_from": rating,
                "rating_to": rating,
                "open_at": open_lines.get(int(k), set()),
            }
        )
    for k, trafo in net.trafo.iterrows():
        hv, lv = int(trafo["hv_bus"]), int(trafo["lv_bus"])
        if not bool(trafo["in_service"]) or hv not in rep or lv not in rep:
            continue
        where = f"trafo {k} ({bus_name[hv]} -> {bus_name[lv]})"
        terms = _trafo_terms(trafo, vn[hv], vn[lv], sn_mva, where, problems)
        if terms is not None:
            out.append({"name": f"trafo {k}", "from": hv, "to": lv, **terms, "open_at": open_trafos.get(int(k), set())})
    closed: list[dict[str, Any]] = []
    bus_shunt: dict[int, complex] = {}
    for branch in out:
        a, b, cut = branch["from"], branch["to"], branch.pop("open_at")
        if a in cut and b in cut:
            continue
        y_s, t = 1 / branch["z_pu"], branch["ratio"]
        y_ff, y_ft, y_tt = (y_s + branch["y_from"]) / t**2, -y_s / t, y_s + branch["y_to"]
        if b in cut:  # floating receiving end: I_t = 0 gives I_f = (Y_ff - Y_ft Y_tf / Y_tt) V_f
            bus_shunt[rep[a]] = bus_shunt.get(rep[a], 0j) + y_ff - y_ft * y_ft / y_tt
        elif a in cut:
            bus_shunt[rep[b]] = bus_shunt.get(rep[b], 0j) + y_tt - y_ft * y_ft / y_ff
        elif rep[a] == rep[b]:
            problems.append(f"{branch['name']} ({bus_name[a]} -> {bus_name[b]}): both ends are one bus "
                            "(joined by closed switches)")  # fmt: skip
        else:
            closed.append({**branch, "from": rep[a], "to": rep[b]})
    return closed, bus_shunt


def _trafo_terms(
    trafo: pd.Series, vn_hv_bus: float, vn_lv_bus: float, sn_mva: float, where: str, problems: list[str]
) -> dict[str, Any] | None:
    """Pandapower's two-winding transformer (T model, no phase shift) as pi-section terms."""
    vn_hv, vn_lv = float(trafo["vn_hv_kv"]), float(trafo["vn_lv_kv"])
    if bool(trafo.get("tap_dependency_table", False) is True):
        problems.append(f"{where}: tap-dependent impedance tables are not supported")
        return None
    tap_type = trafo.get("tap_changer_type")
    position = float(trafo.get("tap_pos", 0.0)) - float(trafo.get("tap_neutral", 0.0))
    if isinstance(tap_type, str) and tap_type and np.isfinite(position) and position != 0:
        step_degree = trafo.get("tap_step_degree", 0.0)
        step_degree = 0.0 if step_degree is None or pd.isna(step_degree) else float(step_degree)
        if tap_type not in ("Ratio", "Symmetrical") or step_degree != 0:
            problems.append(f"{where}: a {tap_type} tap changer off its neutral position (step angle "
                            f"{step_degree:g} degrees) is not supported; only ratio taps are")  # fmt: skip
            return None
        factor = 1.0 + position * float(trafo["tap_step_percent"]) / 100.0
        if trafo.get("tap_side") == "hv":
            vn_hv *= factor
        elif trafo.get("tap_side") == "lv":
            vn_lv *= factor
    rated_lv = float(trafo["vn_lv_kv"])
    parallel, sn = float(trafo["parallel"]), float(trafo["sn_mva"])
    tap_lv = (vn_lv / vn_lv_bus) ** 2 * sn_mva
    z = float(trafo["vk_percent"]) / 100.0 / sn * tap_lv
    r = float(trafo["vkr_percent"]) / 100.0 / sn * tap_lv
    if not (np.isfinite(z) and np.isfinite(r)) or z <= 0 or r < 0 or r > z:
        problems.append(f"{where}: vk_percent={trafo['vk_percent']:g}, vkr_percent={trafo['vkr_percent']:g}: "
                        "needs 0 <= vkr <= vk and vk > 0 (a zero-impedance branch is not supported)")  # fmt: skip
        return None
    r, x = r / parallel, np.sqrt(z**2 - (r * parallel) ** 2) / parallel
    base_z = vn_lv_bus**2 / sn_mva
    pfe_mw = float(trafo["pfe_kw"]) / 1000.0
    ym_mva = float(trafo["i0_percent"]) / 100.0 * sn
    b_mva = -np.sqrt(max(ym_mva**2 - pfe_mw**2, 0.0))
    scale = base_z * parallel / rated_lv**2 / (vn_lv / rated_lv) ** 2
    y_magnetising = complex(pfe_mw * scale, b_mva * scale)
    z_series, y_from, y_to = complex(r, x), y_magnetising / 2, y_magnetising / 2
    if y_magnetising != 0:  # the T model's star as its pi equivalent (pandapower's default trafo_model="t")
        r_ratio = _ratio(trafo, "leakage_resistance_ratio_hv")
        x_ratio = _ratio(trafo, "leakage_reactance_ratio_hv")
        z_a = complex(r * r_ratio, x * x_ratio)
        z_b = complex(r * (1 - r_ratio), x * (1 - x_ratio))
        z_c = 1 / y_magnetising
        z_sum = z_a * z_b + z_a * z_c + z_b * z_c
        z_series, y_from, y_to = z_sum / z_c, z_b / z_sum, z_a / z_sum
    rating = sn * float(trafo["df"]) * parallel / np.sqrt(3.0)
    return {
        "z_pu": z_series,
        "y_from": y_from,
        "y_to": y_to,
        "ratio": (vn_hv / vn_lv) / (vn_hv_bus / vn_lv_bus),
        "rating_from": rating / float(trafo["vn_hv_kv"]),
        "rating_to": rating / rated_lv,
    }


def _ratio(trafo: pd.Series, column: str) -> float:
    value = trafo.get(column)
    return 0.5 if value is None or pd.isna(value) else float(value)


def shunt_elements(net: Any, rep: dict[int, int]) -> list[tuple[int, complex]]:
    """In-service ``shunt`` elements as bus admittances: pandapower's p_mw + j q_mvar drawn at 1 p.u. (times
    ``step``, referred from the shunt's ``vn_kv`` to its bus's), y = (p - j q) / sn_mva (`element_problems` has
    refused step-dependent ones)."""
    out = []
    for _, shunt in _in_service(net, "shunt", rep).iterrows():
        bus = int(shunt["bus"])
        vn_bus = float(net.bus.at[bus, "vn_kv"])
        vn = float(shunt["vn_kv"]) if pd.notna(shunt.get("vn_kv")) else vn_bus
        scale = float(shunt.get("step", 1) or 1) * (vn_bus / vn) ** 2 / float(net.sn_mva)
        out.append((rep[bus], complex(float(shunt["p_mw"]) * scale, -float(shunt["q_mvar"]) * scale)))
    return out


def _in_service(net: Any, kind: str, buses: Mapping[int, Any]) -> pd.DataFrame:
    """The in-service rows of an element table whose bus is in service (in ``buses``); empty if the net has none."""
    table = net.get(kind)
    if table is None or not len(table):
        return pd.DataFrame(columns=["bus", "p_mw", "q_mvar"])
    return table[table["in_service"].astype(bool) & table["bus"].astype(int).isin(list(buses))]


def _powers(table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(p [kW], q [kvar]) of element rows, ``scaling`` applied."""
    scaling = table["scaling"].astype(float).to_numpy() if "scaling" in table else 1.0
    return (table["p_mw"].astype(float).to_numpy() * scaling * 1000.0,
            table["q_mvar"].astype(float).to_numpy() * scaling * 1000.0)  # fmt: skip


def check_elements(net: Any, buses: Mapping[int, Any], problems: list[str]) -> None:
    """Loads and generators whose power depends on the voltage (only constant power is modelled), element powers
    that are not finite numbers, step-dependent shunts: checked before anything is built, so that they are named
    with every other problem."""
    for kind in ("load", "sgen", "storage"):
        table = _in_service(net, kind, buses)
        for column in LOAD_DEPENDENCE:
            if kind != "storage" and column in table and (table[column].fillna(0.0) != 0).any():
                ids = ", ".join(str(i) for i in table.index[table[column].fillna(0.0) != 0][:5])
                problems.append(f"{kind} {ids}: {column} != 0; only constant-power {kind}s are supported")
        p, q = _powers(table)
        for k in table.index[~(np.isfinite(p) & np.isfinite(q))]:
            problems.append(f"{kind} {k}: p_mw or q_mvar is not a finite number")
    shunts = _in_service(net, "shunt", buses)
    for k in shunts.index[shunts.get("step_dependency_table", pd.Series(False, index=shunts.index)).eq(True)]:
        problems.append(f"shunt {k}: step-dependent tables are not supported")


def element_powers(net: Any, kind: str, bus_index: dict[int, int]) -> dict[str, np.ndarray]:
    """The in-service loads, static generators or storage units on in-service buses: ids, feeder bus, p [kW],
    q [kvar] (`element_problems` has checked them)."""
    table = _in_service(net, kind, bus_index)
    p, q = _powers(table)
    return {
        "ids": table.index.to_numpy(dtype=np.int64),
        "bus": np.array([bus_index[int(b)] for b in table["bus"]], dtype=np.int64),
        "p_kw": p,
        "q_kvar": q,
    }


__all__ = ["LOAD_DEPENDENCE", "UNSUPPORTED", "branch_terms", "check_elements", "element_powers", "shunt_elements"]
