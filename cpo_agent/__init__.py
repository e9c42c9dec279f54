"""The CPO side: PI-TD3, baselines, training, evaluation and the agent service."""
