"""Deprecated for one release: `python -m services.launch` is now
`python -m stack.launch` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("services.launch", "stack.launch")
