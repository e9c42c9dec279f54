"""Deprecated for one release: `python -m cpo_agent.seeds` is now
`python -m cpo_agent.reports.seeds` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.seeds", "cpo_agent.reports.seeds")
