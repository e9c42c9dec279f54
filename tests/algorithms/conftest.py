import pytest

from simulator.physics import feeders


@pytest.fixture(scope="module")
def grid():
    """The 34-bus feeder, loaded once per test module."""
    return feeders.load("34bus")
