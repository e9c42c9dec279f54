"""Deprecated for one release: `python -m services.screenshot` is now
`python -m stack.screenshot` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("services.screenshot", "stack.screenshot")
