"""Deprecated for one release: `python -m cpo_agent.generalization` is now
`python -m cpo_agent.reports.generalization` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.generalization", "cpo_agent.reports.generalization")
