"""python -m dso_feed"""

from __future__ import annotations

from dso_feed.config import FeedSettings
from dso_feed.service import run
from services.lifecycle import configure_logging, load_settings, stop_on_signals


def main() -> None:
    settings = load_settings(FeedSettings)
    configure_logging(settings.log_level, "dso_feed")
    run(settings, stop_on_signals())


if __name__ == "__main__":
    main()
