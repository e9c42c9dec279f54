"""PI-TD3, its baselines, the oracle, the voltage shield, training and evaluation: the algorithms, on the physics
library (`simulator.physics`) only."""
