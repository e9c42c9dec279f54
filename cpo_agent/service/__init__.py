"""The CPO agent service: per-charger setpoints from the trained policy every step (``python -m cpo_agent.service``)."""
