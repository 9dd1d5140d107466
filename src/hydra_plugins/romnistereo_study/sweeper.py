"""The sweeper class Hydra instantiates for ``hydra/sweeper=study`` (``conf/hydra/sweeper/study.yaml``)."""

from __future__ import annotations

from romnistereo.apps.study_sweeper import StudySweeper as _StudySweeper


class RomniStudySweeper(_StudySweeper):
    """:class:`romnistereo.apps.study_sweeper.StudySweeper`, registered under Hydra's plugin namespace."""
