"""What the services share: zenoh configuration, key expressions, message schemas, codecs, health."""
