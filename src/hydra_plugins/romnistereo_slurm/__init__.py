"""Hydra plugin package of romnistereo: the SLURM launcher of ``hydra/launcher=slurm`` (Hydra instantiates launchers
only from the ``hydra_plugins`` namespace; the code is :mod:`romnistereo.apps.slurm_launcher`)."""
