"""Where the DSO's capacity limits come from: its own network and its forecast (`simulator.physics.hosting`, the
site's hosting capacity by power flow; the physics library, so that the evaluation prices the same limits)."""

from simulator.physics.hosting import BAND_PU, SiteLimits, band_kept, site_limits

__all__ = ["BAND_PU", "SiteLimits", "band_kept", "site_limits"]
