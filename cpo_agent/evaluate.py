"""Deprecated for one release: `python -m cpo_agent.evaluate` is now
`python -m cpo_agent.algorithms.evaluate` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.evaluate", "cpo_agent.algorithms.evaluate")
