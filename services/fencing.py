"""The receiving end of one decider per site (`services.records.leases`): setpoints carry their decider's lease
epoch, and whoever applies them (the CSMS, the simulator) refuses any below the highest epoch it has seen."""

from __future__ import annotations


class DeciderFence:
    """The highest decider epoch seen for one site. Epoch 0 is an agent without a lease (records off): admitted
    while no leased decider has been seen, refused after one (a fenced deployment does not fall back to unfenced)."""

    def __init__(self) -> None:
        self.highest = 0

    def admits(self, decider_epoch: int) -> bool:
        """Whether setpoints of ``decider_epoch`` may be applied (and remember it as the highest)."""
        if decider_epoch < self.highest:
            return False
        self.highest = decider_epoch
        return True


__all__ = ["DeciderFence"]
