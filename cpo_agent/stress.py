"""Deprecated for one release: `python -m cpo_agent.stress` is now
`python -m cpo_agent.reports.stress` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.stress", "cpo_agent.reports.stress")
