"""Many sites in one agent process: one `Controller` per site (its own gate, statistics, shield and journal),
the policy's forward pass shared by every site ready at the same moment.

Sites on the same network and fleet size share one policy object, so the observations of all of them that are
ready together go through it as one batch (`decision.act`, each row with its own site's forecast where the policy
reads one); a policy that keeps state per batch row between steps (the MPC, `policies.keeps_row_state`) gets one
object per site instead, since the rows of a batch change from step to step. Everything else of a decision (feed
choice, mode, clipping, the shield, the records) stays per site.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import torch

from cpo_agent.algorithms.policies import Policy
from services.schemas import Setpoints
from services.zenoh_session import Received

from .controller import Controller, Prepared
from .decision import act
from .spool import Spool, folder_name
from .witness import Witness

__all__ = ["SiteFleet"]

IDLE_WAIT_S = 0.2
"""How long the loop waits for a sample when no site has a step pending (as one controller's `wait_s`)."""


class SiteFleet:
    """The sites one agent decides, by site name (in the configured order; the first is the default site of the
    status API)."""

    def __init__(self, controllers: Sequence[Controller]) -> None:
        if not controllers:
            raise ValueError("an agent decides at least one site")
        self.controllers = {c.keys.site: c for c in controllers}
        if len(self.controllers) != len(controllers):
            raise ValueError("two controllers for one site")
        self._by_key: dict[str, list[Controller]] = {}
        for controller in controllers:
            for key in subscriptions(controller):
                self._by_key.setdefault(key, []).append(controller)
        self._rank = {site: k for k, site in enumerate(self.controllers)}
        self.witnesses = {c.keys.setpoints: Witness(c) for c in controllers}
        """Each site's witness of its decider's setpoints, by the site's setpoints key (`witness`)."""
        self.spools: dict[str, Spool] = {}
        """Each site's spool of the steps this agent published (`open_spools`; none: records off or not asked)."""
        self._watching = threading.Lock()
        self._watch: dict[str, Controller] = {}
        """The sites that may be ready: those that took input since they were last seen idle (the main loop
        looks at these only, so its work per message does not grow with the sites decided)."""
        self.batch_rows: Counter[int] = Counter()
        """Forward passes by the number of sites they decided (how much batching the timing allowed)."""

    def open_spools(self, folder: Path) -> int:
        """Spool each site's published steps under ``folder``/<site> and hand what a previous run left there to the
        site's witness (recorded once this agent decides it, if the records lack it); the steps handed back: those
        after the site's last recorded decision, of its replay (`main.resume`: a records database that does not know
        the spool's run, or has its steps, takes none)."""
        restored = 0
        for site, controller in self.controllers.items():
            spool = self.spools[site] = Spool(folder / folder_name(site))
            last = controller.resumed_from
            seen = [
                s for s in spool.load()
                if last is not None and s.setpoints.epoch == last["epoch"] and s.setpoints.step > last["step"]
            ]  # fmt: skip
            self.witnesses[controller.keys.setpoints].restore(seen)
            restored += len(seen)
        return restored

    def spool(self, published: Sequence[Controller]) -> None:
        """Keep on local disk the steps just published, until the journal has them (`cpo_agent.service.spool`)."""
        for controller in published:
            spool = self.spools.get(controller.keys.site)
            if spool is None:
                continue
            with controller.lock:
                decided = list(controller.unrecorded)
            for item in decided:
                spool.write(item)

    @property
    def first(self) -> Controller:
        return next(iter(self.controllers.values()))

    def receive(self, received: Received) -> None:
        """Hand a sample to the site(s) whose key it came on (a site's feeder instance is its own, so one); a site's
        setpoints (another decider's, while this agent stands by) to its witness."""
        witness = self.witnesses.get(received.key)
        if witness is not None:
            witness.see(received)
            return
        for controller in self._by_key.get(received.key, ()):
            controller.receive(received)
            self.touch(controller)

    def touch(self, controller: Controller) -> None:
        """Look at this site again (an input came, or its charger link changed)."""
        with self._watching:
            self._watch[controller.keys.site] = controller

    def wait_s(self, now: float) -> float:
        """How long the loop may wait for the next sample: until the earliest pending site's feed wait is over."""
        with self._watching:
            watched = list(self._watch.values())
        return min((c.wait_s(now) for c in watched), default=IDLE_WAIT_S)

    def ready(self, now: float) -> list[Controller]:
        """The sites whose step can be decided now (in the configured order)."""
        with self._watching:
            watched = list(self._watch.values())
        ready, idle = [], []
        for controller in watched:
            if controller.ready(now):
                ready.append(controller)
            elif controller.idle():
                idle.append(controller.keys.site)  # nothing to decide until its next input
        with self._watching:
            for site in idle:
                self._watch.pop(site, None)
        return sorted(ready, key=lambda c: self._rank[c.keys.site])

    def decide(self, ready: Sequence[Controller]) -> list[Setpoints]:
        """Decide every ready site: the observations of those sharing a policy in one forward pass each."""
        prepared: list[tuple[Controller, Prepared | Setpoints]] = [(c, c.prepare()) for c in ready]
        groups: dict[int, tuple[Policy, list[tuple[Controller, Prepared]]]] = {}
        for controller, half in prepared:
            if isinstance(half, Prepared) and half.observed.observation is not None:
                groups.setdefault(id(controller.policy), (controller.policy, []))[1].append((controller, half))
        actions: dict[str, torch.Tensor] = {}
        for policy, members in groups.values():  # each site's decision_ms includes the pass it shared
            batch = act(policy, [half.observed for _, half in members])
            for (controller, _), action in zip(members, batch, strict=True):
                actions[controller.keys.site] = action
            self.batch_rows[len(members)] += 1
        decided = []
        for controller, half in prepared:
            if isinstance(half, Setpoints):
                decided.append(half)
            else:
                decided.append(controller.finish(half, actions.get(controller.keys.site)))
        return decided


def subscriptions(controller: Controller) -> list[str]:
    """The key expressions one site's controller takes in (the agent subscribes to each), and the site's
    setpoints (a standby witnesses its decider's, `witness`)."""
    keys, gate = controller.keys, controller.gate
    if controller.limits_only:  # the DSO speaks OpenADR 3 alone: no feed, no topology, no forecast
        return [gate.fleet_key, keys.voltages, keys.setpoints]
    wanted = [keys.feed_step, gate.fleet_key, keys.voltages, keys.topology, keys.setpoints]
    return wanted + ([keys.forecast] if gate.wants_forecast else [])
