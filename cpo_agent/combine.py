"""Deprecated for one release: `python -m cpo_agent.combine` is now
`python -m cpo_agent.reports.combine` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.combine", "cpo_agent.reports.combine")
