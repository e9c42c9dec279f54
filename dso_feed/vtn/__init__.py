"""The DSO's OpenADR 3.0.1 VTN: programs, events, reports, subscriptions and VENs over REST, OAuth2 client
credentials, RFC 7807 problems, the Grid-Aware Charging 2.2 rules on every program and event it serves
(`services.openadr.gac`), its state in the DSO's own database. ``python -m dso_feed.vtn``."""
