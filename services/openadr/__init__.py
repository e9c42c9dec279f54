"""OpenADR 3 between the DSO and the CPO: the Dutch Grid-Aware Charging rules on programs, VENs and capacity-limit
events (`services.openadr.gac`)."""
