"""Deprecated for one release: `python -m simulator.demo` is now
`python -m simulator.physics.demo` (one folder per layer)."""

from services.deprecated import run_moved

if __name__ == "__main__":
    run_moved("simulator.demo", "simulator.physics.demo")
