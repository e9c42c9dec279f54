"""The CSMS gateway: an OCPP 2.0.1 / 2.1 central system that reports the site's fleet on zenoh and turns the agent's
setpoints into charging profiles."""
