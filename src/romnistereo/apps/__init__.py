"""The command-line applications: romni-train, romni-eval, romni-predict, romni-bench.

The console scripts enter through :mod:`romnistereo.apps.entry`, which sets the process defaults before torch
loads; importing any module here changes nothing in the environment.
"""
