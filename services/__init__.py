"""The transport every service shares: zenoh configuration, key expressions, message schemas, codecs, settings,
security, health and the system of record. It imports no other package of the project; the stack on top lives
in `stack`."""
