"""The physical world, in two layers: `simulator.physics` (feeders, power flow, EV fleet, scenarios and the
vectorized environment; a library that imports nothing else of the project) and `simulator.service` (the
application that stands for the chargers and the grid)."""
