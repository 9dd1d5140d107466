"""The launcher class Hydra instantiates for ``hydra/launcher=slurm`` (``conf/hydra/launcher/slurm.yaml``)."""

from __future__ import annotations

try:  # the optional extra: pip install -e '.[slurm]'; without it Hydra's plugin scan finds nothing here
    from romnistereo.apps.slurm_launcher import SlurmLauncher as _SlurmLauncher
except ImportError:
    _SlurmLauncher = None

if _SlurmLauncher is not None:

    class RomniSlurmLauncher(_SlurmLauncher):
        """:class:`romnistereo.apps.slurm_launcher.SlurmLauncher`, registered under Hydra's plugin namespace."""
