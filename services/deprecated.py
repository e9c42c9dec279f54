"""Commands whose module moved keep working for one release: the old module runs the new one and says so."""

from __future__ import annotations

import runpy
import sys

__all__ = ["run_moved"]


def run_moved(old: str, new: str) -> None:
    """Run ``python -m new`` with this process's arguments after one deprecation line on stderr.

    The new module is run by name (``runpy``), not imported here, so the old place of a command adds no import
    from a lower layer to a higher one (`.importlinter`).
    """
    print(
        f"DEPRECATED: `python -m {old}` is now `python -m {new}`; the old name works for this release only.",
        file=sys.stderr,
        flush=True,
    )
    sys.argv[0] = new
    runpy.run_module(new, run_name="__main__", alter_sys=True)
