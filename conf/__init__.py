"""The Hydra configs of the romni-* apps, installed as the package ``romnistereo.conf`` (``pkg://romnistereo.conf``).

This file only makes the folder a package: Hydra reads ``pkg://`` configs from packages that have one.
"""
