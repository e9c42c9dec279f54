"""Any radial pandapower network as a `Feeder`: SimBench's grids by code, a user's net saved with `pandapower.to_json`.

Names: ``simbench:<code>`` (any code of `simbench.collect_all_simbench_codes` whose switching state is radial, e.g.
``simbench:1-LV-semiurb4--0-sw``, read from the ``simbench`` package's own data) and ``pandapower:<path.json>``.

What is kept of pandapower's balanced model (the defaults of ``pandapower.runpp``):

- **lines**: pi sections; series ``r_ohm_per_km``, ``x_ohm_per_km`` times ``length_km`` over ``parallel``; the shunt
  ``g_us_per_km`` and ``c_nf_per_km`` (at the net's ``f_hz``) times length and ``parallel``, half at each end;
  rating ``max_i_ka * df * parallel``.
- **two-winding transformers**: the short-circuit impedance from ``vk_percent``, ``vkr_percent`` on ``sn_mva``
  referred to the low-voltage side, the magnetising admittance from ``pfe_kw`` and ``i0_percent``, pandapower's
  default T model turned into its exact pi equivalent (the leakage split ``leakage_*_ratio_hv``, 0.5 by default),
  and the off-nominal ratio (``vn_hv_kv / vn_lv_kv`` over the buses' nominal ratio) with a ratio tap changer's
  position (``tap_changer_type`` ``"Ratio"`` or ``"Symmetrical"`` without a step angle; pandapower, too, ignores
  the position when the type is empty); rating ``sn_mva * df * parallel`` at either side's rated voltage.
  **Dropped: the phase shift** (``shift_degree``). On a radial network it turns the angle of every voltage below the
  transformer by the shift and changes no magnitude, current or loading; the power flow's angles there differ
  from pandapower's by the shift.
- **switches**: a closed bus-bus switch joins its buses (one bus, the lowest index names it), an open one leaves
  them apart; an open line or transformer switch takes its branch out; a closed one changes nothing.
- **loads** and **static generators** (``sgen``, PV), in service, ``p_mw * scaling`` and ``q_mvar * scaling``
  summed per bus as constant-power injections: the bus's nominal load (``pd_kw``, ``qd_kvar``, net of the
  generators' reactive power) and nominal PV (``pv_kw``). Loads and generators at the slack bus do not change any
  voltage and are left out.
- the **external grid** is the slack, at its ``vm_pu``; parallel branches between two buses stay separate branches
  (each keeps its current and rating) and count as one connection for radiality.

- **shunts** (``shunt``): a bus admittance, pandapower's ``p_mw`` and ``q_mvar`` at 1 p.u. times ``step``.
- **storage** (``storage``): a constant-power element like a load (``p_mw`` > 0 charging), with its own series (a
  SimBench future scenario's batteries); not part of the bus's nominal load.

Anything else the net holds in service (three-winding transformers, voltage-controlled generators, wards,
impedances, DC lines, asymmetric elements, voltage- or current-dependent loads, phase-shifting taps) is named as a
problem, together with loops (their buses), buses cut off from the slack, zero-impedance branches
and a missing or second external grid: `load` raises one `FeederError` that lists every problem.
"""

from __future__ import annotations

import os
import warnings
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import pandas as pd

from simulator.physics.network import Feeder, FeederError

__all__ = ["PREFIXES", "Grid", "from_pandapower", "is_grid_name", "load", "load_net", "simbench_codes"]

PREFIXES = ("simbench:", "pandapower:")
_UNSUPPORTED = {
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
_LOAD_DEPENDENCE = ("const_z_percent", "const_i_percent", "const_z_p_percent", "const_i_p_percent",
                    "const_z_q_percent", "const_i_q_percent")  # fmt: skip


@dataclass(frozen=True, eq=False)
class Grid:
    """A pandapower net and the `Feeder` made of it, with where each of its loads and generators sits."""

    name: str
    net: Any
    """The source ``pandapowerNet`` (not to be changed: the feeder was computed from it)."""
    feeder: Feeder
    bus_index: dict[int, int]
    """pandapower bus -> feeder bus index (buses joined by a closed switch share one)."""
    load_ids: np.ndarray
    """pandapower indices of the in-service loads the feeder carries."""
    load_bus: np.ndarray
    """Feeder bus of each of them."""
    sgen_ids: np.ndarray
    sgen_bus: np.ndarray
    storage_ids: np.ndarray
    """pandapower indices of the in-service storage units (constant power, load convention)."""
    storage_bus: np.ndarray

    def on_buses(self, kind: str, values: np.ndarray) -> np.ndarray:
        """Per-element values [T, elements] of the grid's ``"load"``, ``"sgen"`` or ``"storage"`` elements (in
        ``load_ids`` / ``sgen_ids`` / ``storage_ids`` order) summed onto the feeder's buses [T, n_buses]; 0 at the
        slack."""
        where = {"load": self.load_bus, "sgen": self.sgen_bus, "storage": self.storage_bus}[kind]
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] != where.size:
            raise ValueError(f"{kind} values must have shape [T, {where.size}], got {values.shape}")
        out = np.zeros((values.shape[0], self.feeder.n_buses))
        np.add.at(out.T, where, values.T)
        out[:, 0] = 0.0
        return out


def is_grid_name(name: str) -> bool:
    """Whether ``name`` names a network this module imports (``simbench:`` or ``pandapower:``)."""
    return name.startswith(PREFIXES)


@cache
def simbench_codes() -> tuple[str, ...]:
    """Every SimBench code the installed ``simbench`` package knows."""
    import simbench

    return tuple(simbench.collect_all_simbench_codes())


def load_net(name: str) -> Any:
    """The pandapower net a grid name stands for (a fresh copy each call)."""
    if name.startswith("simbench:"):
        code = name.removeprefix("simbench:")
        if code not in simbench_codes():
            low_voltage = [c for c in simbench_codes() if "-LV-" in c and c.endswith("--0-sw")]
            raise FeederError(f"unknown SimBench code {code!r}; radial ones include {', '.join(low_voltage[:4])}, …")
        import simbench

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pandas and pandapower deprecation chatter while reading the CSVs
            return simbench.get_simbench_net(code)
    if name.startswith("pandapower:"):
        path = name.removeprefix("pandapower:")
        import pandapower

        if not os.path.isfile(path):
            raise FeederError(f"no pandapower network file {path!r}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return pandapower.from_json(path)
        except Exception as exc:  # pandapower raises many kinds for a file that is not a saved net
            raise FeederError(f"{path!r} is not a network saved with pandapower.to_json: {exc}") from exc
    raise FeederError(f"{name!r} is not a grid name: use simbench:<code> or pandapower:<path.json>")


def load(name: str) -> Grid:
    """The grid of a name (see the module doc), imported once per process (a user's file again when it changed)."""
    if name.startswith("pandapower:"):
        path = name.removeprefix("pandapower:")
        stamp = os.stat(path).st_mtime_ns if os.path.isfile(path) else None
        return _load_cached(name, stamp)
    return _load_cached(name, None)


@cache
def _load_cached(name: str, _stamp: int | None) -> Grid:
    return from_pandapower(load_net(name), name=name)


def from_pandapower(net: Any, *, name: str) -> Grid:
    """Import a radial pandapower net (see the module doc).

    Raises:
        FeederError: with every problem found (``FeederError.problems``); nothing is built then.
    """
    problems: list[str] = []
    buses = net.bus[net.bus["in_service"].astype(bool)]
    bus_name = {int(b): _bus_label(b, buses.at[b, "name"]) for b in buses.index}
    for element, what in _UNSUPPORTED.items():
        table = net.get(element, None)
        if table is not None and len(table) and table["in_service"].astype(bool).any():
            ids = ", ".join(str(i) for i in table.index[table["in_service"].astype(bool)][:5])
            problems.append(f"{element} {ids}: {what} is not supported (radial constant-power model)")
    slacks = net.ext_grid[net.ext_grid["in_service"].astype(bool)] if "ext_grid" in net else pd.DataFrame()
    if len(slacks) == 0:
        problems.append("no external grid in service: exactly one is needed as the slack")
    elif len(slacks) > 1:
        problems.append(f"{len(slacks)} external grids in service (ext_grid {', '.join(map(str, slacks.index))}): "
                        "exactly one is needed as the slack")  # fmt: skip
    element_problems: list[str] = []  # apart: they do not keep the topology from being checked
    _element_problems(net, bus_name, element_problems)
    parent = {b: b for b in bus_name}
    _join_switched_buses(net, parent, bus_name, problems)
    rep = {b: _root(parent, b) for b in bus_name}
    branches, bus_shunt = _branches(net, rep, bus_name, problems)
    if not branches and not problems:
        problems.append("no line or transformer in service: a network needs at least one branch")
    if problems:  # radiality needs one slack and sound branches
        raise FeederError(problems + element_problems)
    slack = rep[int(slacks.iloc[0]["bus"])]
    members = sorted(set(rep.values()))
    order = [slack] + [b for b in members if b != slack]
    index = {b: k for k, b in enumerate(order)}
    _check_radial(order, branches, bus_name, problems)
    if problems or element_problems:
        raise FeederError(problems + element_problems)
    bus_index = {b: index[rep[b]] for b in bus_name}
    vn_kv = np.array([float(buses.at[b, "vn_kv"]) for b in order])
    s_base_kva = float(net.sn_mva) * 1000.0
    loads = _elements(net, "load", bus_index)
    sgens = _elements(net, "sgen", bus_index)
    storage = _elements(net, "storage", bus_index)
    n = len(order)
    pd_kw, qd_kvar, pv_kw = np.zeros(n), np.zeros(n), np.zeros(n)
    np.add.at(pd_kw, loads["bus"], loads["p_kw"])
    np.add.at(qd_kvar, loads["bus"], loads["q_kvar"])
    np.add.at(pv_kw, sgens["bus"], sgens["p_kw"])
    np.add.at(qd_kvar, sgens["bus"], -sgens["q_kvar"])
    for array in (pd_kw, qd_kvar, pv_kw):
        array[0] = 0.0
    shunt_bus_pu = np.zeros(n, dtype=np.complex128)
    for bus, y in bus_shunt.items():
        shunt_bus_pu[index[bus]] += y
    for bus, y in _shunt_elements(net, rep):
        shunt_bus_pu[index[bus]] += y
    columns = {key: np.array([b[key] for b in branches]) for key in branches[0]}
    z_base_to = vn_kv[[index[b["to"]] for b in branches]] ** 2 * 1000.0 / s_base_kva
    arrays: dict[str, np.ndarray] = {
        "bus_ids": np.array(order, dtype=np.int64),
        "line_from": np.array([index[b["from"]] for b in branches], dtype=np.int64),
        "line_to": np.array([index[b["to"]] for b in branches], dtype=np.int64),
        "r_ohm": columns["z_pu"].real * z_base_to,
        "x_ohm": columns["z_pu"].imag * z_base_to,
        "pd_kw": pd_kw,
        "qd_kvar": qd_kvar,
        "bus_vn_kv": vn_kv,
        "tap_ratio": columns["ratio"].astype(float),
        "shunt_from_pu": columns["y_from"].astype(np.complex128),
        "shunt_to_pu": columns["y_to"].astype(np.complex128),
        "rating_from_ka": columns["rating_from"].astype(float),
        "rating_to_ka": columns["rating_to"].astype(float),
        "pv_kw": pv_kw,
        "shunt_bus_pu": shunt_bus_pu,
    }
    for array in arrays.values():
        array.setflags(write=False)
    kinds = {kind: int(sum(b["name"].startswith(kind) for b in branches)) for kind in ("line", "trafo")}
    feeder = Feeder(
        name=name,
        s_base_kva=s_base_kva,
        v_base_kv=float(vn_kv[0]),
        slack_vm_pu=float(slacks.iloc[0]["vm_pu"]),
        charger_placement="load",
        branch_names=tuple(b["name"] for b in branches),
        notes=(
            f"pandapower net {getattr(net, 'name', '') or name}: {n} buses, {kinds['line']} lines, "
            f"{kinds['trafo']} transformers, {len(loads['bus'])} loads, {len(sgens['bus'])} static generators, "
            f"{len(storage['bus'])} storage units; "
            "transformer phase shifts dropped (magnitudes exact on a radial net)"
        ),
        **arrays,
    )
    return Grid(
        name=name,
        net=net,
        feeder=feeder,
        bus_index=bus_index,
        load_ids=loads["ids"],
        load_bus=loads["bus"],
        sgen_ids=sgens["ids"],
        sgen_bus=sgens["bus"],
        storage_ids=storage["ids"],
        storage_bus=storage["bus"],
    )


def _bus_label(bus: Any, name: Any) -> str:
    return f"bus {int(bus)}" + (f" ({name})" if isinstance(name, str) and name else "")


def _root(parent: dict[int, int], b: int) -> int:
    while parent[b] != b:
        parent[b] = parent[parent[b]]
        b = parent[b]
    return b


def _join_switched_buses(net: Any, parent: dict[int, int], bus_name: dict[int, str], problems: list[str]) -> None:
    """Union the buses of every closed bus-bus switch (the lower index represents the group)."""
    switches = net.switch if "switch" in net else pd.DataFrame(columns=["et", "closed"])
    closed = switches[(switches["et"] == "b") & switches["closed"].astype(bool)]
    for k, row in closed.iterrows():
        a, b = int(row["bus"]), int(row["element"])
        if a not in parent or b not in parent:
            continue  # a switch to a bus out of service joins nothing
        if "z_ohm" in row and float(row["z_ohm"] or 0.0) > 0:
            problems.append(f"switch {k}: a closed bus-bus switch with z_ohm={row['z_ohm']:g} is not supported")
            continue
        ra, rb = _root(parent, a), _root(parent, b)
        parent[max(ra, rb)] = min(ra, rb)


def _open_ends(net: Any, kind: str) -> dict[int, set[int]]:
    """Branch index -> the buses at which an open switch of type ``kind`` (``"l"`` or ``"t"``) cuts it."""
    out: dict[int, set[int]] = {}
    if "switch" not in net or not len(net.switch):
        return out
    switches = net.switch
    for _, row in switches[(switches["et"] == kind) & ~switches["closed"].astype(bool)].iterrows():
        out.setdefault(int(row["element"]), set()).add(int(row["bus"]))
    return out


def _branches(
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


def _shunt_elements(net: Any, rep: dict[int, int]) -> list[tuple[int, complex]]:
    """In-service ``shunt`` elements as bus admittances: pandapower's p_mw + j q_mvar drawn at 1 p.u. (times
    ``step``, referred from the shunt's ``vn_kv`` to its bus's), y = (p - j q) / sn_mva (`_element_problems` has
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


def _element_problems(net: Any, buses: Mapping[int, Any], problems: list[str]) -> None:
    """Loads and generators whose power depends on the voltage (only constant power is modelled), element powers
    that are not finite numbers, step-dependent shunts: checked before anything is built, so that they are named
    with every other problem."""
    for kind in ("load", "sgen", "storage"):
        table = _in_service(net, kind, buses)
        for column in _LOAD_DEPENDENCE:
            if kind != "storage" and column in table and (table[column].fillna(0.0) != 0).any():
                ids = ", ".join(str(i) for i in table.index[table[column].fillna(0.0) != 0][:5])
                problems.append(f"{kind} {ids}: {column} != 0; only constant-power {kind}s are supported")
        p, q = _powers(table)
        for k in table.index[~(np.isfinite(p) & np.isfinite(q))]:
            problems.append(f"{kind} {k}: p_mw or q_mvar is not a finite number")
    shunts = _in_service(net, "shunt", buses)
    for k in shunts.index[shunts.get("step_dependency_table", pd.Series(False, index=shunts.index)).eq(True)]:
        problems.append(f"shunt {k}: step-dependent tables are not supported")


def _elements(net: Any, kind: str, bus_index: dict[int, int]) -> dict[str, np.ndarray]:
    """The in-service loads, static generators or storage units on in-service buses: ids, feeder bus, p [kW],
    q [kvar] (`_element_problems` has checked them)."""
    table = _in_service(net, kind, bus_index)
    p, q = _powers(table)
    return {
        "ids": table.index.to_numpy(dtype=np.int64),
        "bus": np.array([bus_index[int(b)] for b in table["bus"]], dtype=np.int64),
        "p_kw": p,
        "q_kvar": q,
    }


def _check_radial(
    order: list[int], branches: Iterable[dict[str, Any]], bus_name: dict[int, str], problems: list[str]
) -> None:
    """Loops (each with its buses and the branch that closes it) and buses cut off from the slack."""
    parent = {b: b for b in order}
    adjacent: dict[int, set[int]] = {b: set() for b in order}
    seen_pairs: set[tuple[int, int]] = set()
    for branch in branches:
        a, b = branch["from"], branch["to"]
        pair = (min(a, b), max(a, b))
        if pair in seen_pairs:
            continue  # a parallel branch: one connection
        seen_pairs.add(pair)
        ra, rb = _root(parent, a), _root(parent, b)
        if ra == rb:
            loop = _path(adjacent, a, b)
            shown = ", ".join(bus_name[x] for x in loop[:12]) + (" …" if len(loop) > 12 else "")
            problems.append(f"{branch['name']} closes a loop through {len(loop)} buses ({shown}): the network must "
                            "be radial (open a switch in the loop)")  # fmt: skip
            continue
        parent[max(ra, rb)] = min(ra, rb)
        adjacent[a].add(b)
        adjacent[b].add(a)
    slack_root = _root(parent, order[0])
    cut = [b for b in order if _root(parent, b) != slack_root]
    if cut:
        shown = ", ".join(bus_name[b] for b in cut[:10]) + (" …" if len(cut) > 10 else "")
        problems.append(f"{len(cut)} bus(es) not connected to the external grid: {shown}")


def _path(adjacent: dict[int, set[int]], start: int, goal: int) -> list[int]:
    """The buses on the tree path from start to goal (breadth-first)."""
    came_from: dict[int, int | None] = {start: None}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        if node == goal:
            break
        for nxt in adjacent[node]:
            if nxt not in came_from:
                came_from[nxt] = node
                queue.append(nxt)
    path: list[int] = []
    node_or_none: int | None = goal
    while node_or_none is not None:
        path.append(node_or_none)
        node_or_none = came_from[node_or_none]
    return path[::-1]
