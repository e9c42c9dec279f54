"""Deprecated for one release: `python -m cpo_agent.sb3_baselines` is now
`python -m cpo_agent.algorithms.sb3_baselines` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.sb3_baselines", "cpo_agent.algorithms.sb3_baselines")
