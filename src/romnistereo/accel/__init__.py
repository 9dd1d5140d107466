"""Optional speed paths for the reference network in :mod:`romnistereo.model`."""
