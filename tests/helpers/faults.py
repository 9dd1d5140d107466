"""Fault injection for subprocess tests (importable with PYTHONPATH=tests/helpers)."""

from __future__ import annotations

import os

import lightning as L


class CrashOnRank(L.Callback):
    """Raise on one DDP rank at a given step, to check that the whole job exits instead of hanging."""

    def __init__(self, rank: int = 1, step: int = 1) -> None:
        self.rank = rank
        self.step = step

    def on_train_batch_start(self, trainer: L.Trainer, *_: object) -> None:
        if trainer.global_rank == self.rank and trainer.global_step >= self.step:
            raise RuntimeError(f"injected failure on rank {self.rank} (pid {os.getpid()})")


class SlowSteps(L.Callback):
    """Sleep after every batch so a test can kill the run mid-way at a predictable pace."""

    def __init__(self, seconds: float = 0.3) -> None:
        self.seconds = seconds

    def on_train_batch_end(self, *_: object) -> None:
        import time

        time.sleep(self.seconds)


class KillOnce(L.Callback):
    """SIGKILL this process at the start of training step ``step``, once: the ``marker`` file it writes first keeps
    the resumed run (which composes the same callbacks) from being killed again."""

    def __init__(self, step: int, marker: str) -> None:
        self.step = step
        self.marker = marker

    def on_train_batch_start(self, trainer: L.Trainer, *_: object) -> None:
        import signal
        from pathlib import Path

        if trainer.global_step == self.step and not Path(self.marker).exists():
            Path(self.marker).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)


class SlowFirstAttempt(SlowSteps):
    """SlowSteps in a SLURM job's first attempt only (SLURM_RESTART_COUNT unset or 0): a requeued job runs at full
    speed, so that a test's time limit signals the first attempt mid-training and not the requeued one."""

    def on_train_batch_end(self, *args: object) -> None:
        if os.environ.get("SLURM_RESTART_COUNT", "0") in ("", "0"):
            super().on_train_batch_end(*args)


class SignalOnce(L.Callback):
    """Send this process ``signum`` (by name) at the start of training step ``step``, once (``marker`` as in
    :class:`KillOnce`): a SLURM signal at a chosen step."""

    def __init__(self, step: int, marker: str, signum: str = "SIGUSR1") -> None:
        self.step = step
        self.marker = marker
        self.signum = signum

    def on_train_batch_start(self, trainer: L.Trainer, *_: object) -> None:
        import signal
        from pathlib import Path

        if trainer.global_step == self.step and not Path(self.marker).exists():
            Path(self.marker).write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.Signals[self.signum])


class CellFaults(L.Callback):
    """Fail or SIGKILL one cell of a sweep: ``ROMNI_FAIL_CELL`` / ``ROMNI_KILL_CELL`` = ``<variant>:<seed>:<step>``
    (the run of that variant and seed raises / is killed at the start of that step). The variables are set for the
    first launch only, so a resumed or restarted run trains through."""

    def __init__(self, variant: str, seed: int) -> None:
        self.cell = f"{variant}:{seed}"

    def on_train_batch_start(self, trainer: L.Trainer, *_: object) -> None:
        import signal

        for name in ("ROMNI_FAIL_CELL", "ROMNI_KILL_CELL"):
            cell, _, step = os.environ.get(name, "::").rpartition(":")
            if cell == self.cell and step and trainer.global_step == int(step):
                if name == "ROMNI_FAIL_CELL":
                    raise RuntimeError(f"injected failure of {self.cell} at step {step}")
                os.kill(os.getpid(), signal.SIGKILL)
