"""python -m cpo_agent.service"""

from __future__ import annotations

import sys

from cpo_agent.registry import PolicyError
from cpo_agent.service.config import AgentSettings
from cpo_agent.service.main import run
from services.codec import MessageError
from services.lifecycle import configure_logging, load_settings, stop_on_signals


def main() -> None:
    settings = load_settings(AgentSettings)
    log = configure_logging(settings.log_level, "cpo_agent")
    try:
        run(settings, stop_on_signals())
    except (PolicyError, MessageError) as exc:
        log.error("%s", exc)
        sys.exit(2)


if __name__ == "__main__":
    main()
