"""The physical world: feeders, power flow, EV fleet, scenarios and the vectorized environment."""
