"""OCPP as one typed, versioned boundary below the CSMS and the emulated station: the dialect of each version
(`dialects`), the version-neutral messages (`messages`), one meter-value reader (`meter`), the frame and schema
checks (`framing`) and the plausibility rules (`plausibility`)."""
