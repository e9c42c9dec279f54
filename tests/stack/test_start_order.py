"""The order in which `LocalStack.start_all` starts a stack's services, without starting any: the hook that must
run before the day (`before_simulator`: a standby agent up, external charge points connected) runs once, before the
first simulator, also where a many-site stack's simulators are ``simulator@site1``, ``simulator@site2``, ..."""

import pytest

from stack import local
from stack.config import service_of
from stack.local import LocalStack, StackConfig


@pytest.mark.parametrize("sites", [None, "34bus:2", "34bus:2,123bus:1:500"])
def test_the_hook_before_the_day_runs_once_before_the_first_simulator(tmp_path, monkeypatch, sites):
    config = StackConfig(out=tmp_path / "stack", sites=sites, steps=4, chargers_via="zenoh", standby_agent=True)
    events: list[str] = []
    monkeypatch.setattr(local, "connect", lambda url: type("Engine", (), {"dispose": lambda self: None})())
    monkeypatch.setattr(local, "ensure_schema", lambda engine: None)
    stack = LocalStack(config)
    monkeypatch.setattr(stack, "start", events.append)
    monkeypatch.setattr(stack, "wait_healthy", lambda timeout_s: None)
    stack.start_all_after_router(before_simulator=lambda: events.append("hook"))
    simulators = [s for s in config.services if service_of(s) == "simulator"]
    assert events.count("hook") == 1 and simulators
    assert events.index("hook") == events.index(simulators[0]) - 1
    assert events.index("cpo_agent@standby") < events.index("hook")
