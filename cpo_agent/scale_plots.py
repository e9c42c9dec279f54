"""Deprecated for one release: `python -m cpo_agent.scale_plots` is now
`python -m cpo_agent.reports.scale_plots` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("cpo_agent.scale_plots", "cpo_agent.reports.scale_plots")
