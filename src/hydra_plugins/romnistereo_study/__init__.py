"""Hydra plugin package of romnistereo: the sweeper of ``hydra/sweeper=study`` (Hydra instantiates sweepers only
from the ``hydra_plugins`` namespace; the code is :mod:`romnistereo.apps.study_sweeper`)."""
