"""One module per revision, oldest first (r0001, r0002, ...)."""
