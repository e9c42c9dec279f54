"""The DSO feed service: topology, bus loads, PV and prices over Eclipse Zenoh."""
