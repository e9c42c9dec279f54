"""The layout of the state of eq. (14): the one place that says which block of an observation sits where.

An observation of a feeder with ``n_buses`` buses (slack first) and ``n_chargers`` ports is, in order:
3 global values (sin and cos of the hour, the charging price), the net active and reactive injection of every
non-slack bus, then per port its SoC, its steps left and its bus. `simulator.physics.dynamics.ChargingPhysics.observe`
writes it; the environment, the policies' networks, the registry and the checkpoints read its sizes from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["PORT_FEATURES", "ObservationLayout"]

PORT_FEATURES = 5
"""Per-port features `ObservationLayout.split` gathers: SoC, steps left, bus position, p and q at its bus."""


@dataclass(frozen=True)
class ObservationLayout:
    """Offsets of the blocks of eq. (14) for one feeder size and fleet size."""

    n_buses: int
    """Buses of the feeder, slack included."""
    n_chargers: int
    """Charging ports."""

    GLOBAL_VALUES = 3
    """sin(hour), cos(hour), charging price."""

    @property
    def bus_block(self) -> int:
        """Entries of one per-bus block (p or q): every non-slack bus."""
        return self.n_buses - 1

    @property
    def global_size(self) -> int:
        """Entries before the first per-port block: the global values and the p and q blocks."""
        return self.GLOBAL_VALUES + 2 * self.bus_block

    @property
    def size(self) -> int:
        """Length of one observation."""
        return self.global_size + 3 * self.n_chargers

    def block(self, name: str) -> slice:
        """Where a named block sits: ``"global"``, ``"p"``, ``"q"``, ``"soc"``, ``"steps_left"`` or ``"bus"``."""
        g, n, i = self.GLOBAL_VALUES, self.bus_block, self.n_chargers
        starts = {
            "global": (0, g),
            "p": (g, g + n),
            "q": (g + n, g + 2 * n),
            "soc": (self.global_size, self.global_size + i),
            "steps_left": (self.global_size + i, self.global_size + 2 * i),
            "bus": (self.global_size + 2 * i, self.global_size + 3 * i),
        }
        if name not in starts:
            raise KeyError(f"unknown block {name!r}; choose one of {', '.join(starts)}")
        return slice(*starts[name])

    def split(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(global part [B, global_size], per-port features [B, n_chargers, PORT_FEATURES]): SoC, steps left,
        bus position, and the net p and q at the port's own bus."""
        soc = observation[:, self.block("soc")]
        steps_left = observation[:, self.block("steps_left")]
        bus_position = observation[:, self.block("bus")]
        # Clamped so that a malformed observation gives a wrong answer for that port, not an index error.
        bus = ((bus_position * self.n_buses).round().long() - 1).clamp(0, self.bus_block - 1)
        p_bus = observation[:, self.block("p")].gather(1, bus)
        q_bus = observation[:, self.block("q")].gather(1, bus)
        global_part = observation[:, : self.global_size]
        return global_part, torch.stack([soc, steps_left, bus_position, p_bus, q_bus], dim=2)
