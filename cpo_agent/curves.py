"""Deprecated for one release: `python -m cpo_agent.curves` is now
`python -m cpo_agent.reports.curves` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.curves", "cpo_agent.reports.curves")
