"""Deprecated for one release: `python -m cpo_agent.train` is now
`python -m cpo_agent.algorithms.train` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.train", "cpo_agent.algorithms.train")
