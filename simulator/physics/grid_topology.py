"""The topology checks of the pandapower importer (`simulator.physics.grids`): buses joined by closed bus-bus
switches (union-find), and a radial network: every loop named with its buses, every bus cut off from the slack."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any

import pandas as pd


def bus_label(bus: Any, name: Any) -> str:
    """How a problem names a bus: its index and, when it has one, its name."""
    return f"bus {int(bus)}" + (f" ({name})" if isinstance(name, str) and name else "")


def root(parent: dict[int, int], b: int) -> int:
    """The bus that represents ``b``'s group (union-find with path halving)."""
    while parent[b] != b:
        parent[b] = parent[parent[b]]
        b = parent[b]
    return b


def join_switched_buses(net: Any, parent: dict[int, int], bus_name: dict[int, str], problems: list[str]) -> None:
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
        ra, rb = root(parent, a), root(parent, b)
        parent[max(ra, rb)] = min(ra, rb)


def check_radial(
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
        ra, rb = root(parent, a), root(parent, b)
        if ra == rb:
            loop = path(adjacent, a, b)
            shown = ", ".join(bus_name[x] for x in loop[:12]) + (" …" if len(loop) > 12 else "")
            problems.append(f"{branch['name']} closes a loop through {len(loop)} buses ({shown}): the network must "
                            "be radial (open a switch in the loop)")  # fmt: skip
            continue
        parent[max(ra, rb)] = min(ra, rb)
        adjacent[a].add(b)
        adjacent[b].add(a)
    slack_root = root(parent, order[0])
    cut = [b for b in order if root(parent, b) != slack_root]
    if cut:
        shown = ", ".join(bus_name[b] for b in cut[:10]) + (" …" if len(cut) > 10 else "")
        problems.append(f"{len(cut)} bus(es) not connected to the external grid: {shown}")


def path(adjacent: dict[int, set[int]], start: int, goal: int) -> list[int]:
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


__all__ = ["bus_label", "check_radial", "join_switched_buses", "path", "root"]
