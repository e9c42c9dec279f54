"""python -m simulator.service"""

from __future__ import annotations

from services.lifecycle import configure_logging, load_settings, stop_on_signals
from simulator.service.config import SimSettings
from simulator.service.main import run


def main() -> None:
    settings = load_settings(SimSettings)
    configure_logging(settings.log_level, "simulator")
    run(settings, stop_on_signals())


if __name__ == "__main__":
    main()
