"""The physics library: feeders, power flow, EV fleet, scenarios and the vectorized environment. It imports no
other package of the project (`.importlinter`)."""
