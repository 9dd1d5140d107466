"""The training loader: per-epoch augmentation draws, rank-sharded shuffling and exact mid-epoch resumption.

* :class:`EpochSampler` yields ``(index, epoch)`` pairs. The dataset draws a frame's augmentation from a generator
  seeded by ``(seed, epoch, frame)`` (:meth:`OmniMVSDataset.rng`), so the draws depend on nothing else: not on the
  number of workers, on persistent workers (whose dataset copies never see a ``set_epoch`` of the main process),
  nor on the rank. Lightning tells the sampler the epoch (``set_epoch``) before each training epoch, also with
  ``use_distributed_sampler: false``.
* The epoch's order is one permutation of all frames, seeded by ``(seed, epoch)`` and independent of the world
  size; rank ``r`` of ``w`` takes positions ``r, r + w, ...`` of it, cut to a common length, so that no frame is
  seen twice in an epoch and every rank runs the same number of batches (DDP needs that); up to ``w - 1`` frames,
  different ones each epoch, are left out of an epoch.
* :class:`ResumableDataLoader` is stateful in Lightning's sense (``state_dict`` / ``load_state_dict``, saved in
  every checkpoint): it counts the batches it handed to the training loop (not the indices the sampler produced
  ahead for the workers), so a run resumed from a mid-epoch checkpoint trains on the rest of that epoch in the
  order a never-stopped run would have, and one resumed from an epoch-end checkpoint starts the next epoch.
"""

from __future__ import annotations

import bisect
import os
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

#: A training item: ``(index into the dataset, epoch)``.
EpochIndex = tuple[int, int]


def available_cpus() -> int:
    """CPUs this process may use: its affinity mask (``os.sched_getaffinity``), capped by ``SLURM_CPUS_PER_TASK``.

    ``os.cpu_count()`` counts the whole machine, which on a shared cluster node is far more than a job's share.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cpus = os.cpu_count() or 1
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "").strip()
    if slurm:
        try:
            cpus = min(cpus, int(slurm)) if int(slurm) > 0 else cpus
        except ValueError:
            pass  # a malformed variable is SLURM's business; the affinity mask still holds
    return max(1, cpus)


def default_num_workers(limit: int = 4) -> int:
    """Loader worker processes when none are configured: ``min(limit, CPUs - 1)`` of :func:`available_cpus`
    (one CPU stays with the training process; 0 workers on one CPU)."""
    return max(0, min(limit, available_cpus() - 1))


def split_index(item: int | Sequence[int]) -> tuple[int, int | None]:
    """``index`` or ``(index, epoch)`` -> ``(index, epoch or None)``."""
    if isinstance(item, (tuple, list)):
        if len(item) != 2:
            raise TypeError(f"a dataset item is an index or an (index, epoch) pair, got {item!r}")
        return int(item[0]), int(item[1])
    return int(item), None


class FrameConcat(Dataset):
    """Several datasets one after the other, indexed by ``index`` or ``(index, epoch)`` (``ConcatDataset`` takes
    plain indices only)."""

    def __init__(self, datasets: Sequence[Dataset]) -> None:
        if not datasets:
            raise ValueError("FrameConcat needs at least one dataset")
        self.datasets = list(datasets)
        self.cumulative: list[int] = []
        total = 0
        for ds in self.datasets:
            total += len(ds)  # type: ignore[arg-type]
            self.cumulative.append(total)

    def __len__(self) -> int:
        return self.cumulative[-1]

    def __getitem__(self, item: int | Sequence[int]) -> Any:
        index, epoch = split_index(item)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames")
        which = bisect.bisect_right(self.cumulative, index)
        local = index - (self.cumulative[which - 1] if which else 0)
        return self.datasets[which][(local, epoch) if epoch is not None else local]


class EpochSampler(DistributedSampler):
    """Training order: ``(index, epoch)`` pairs, shuffled per epoch, sharded over ranks, resumable mid-epoch.

    A ``DistributedSampler`` by type only, so that Lightning (``use_distributed_sampler``) never wraps it in a
    second, sharding one; everything it does is its own.

    Args:
        length: frames in the dataset.
        seed: the permutation of epoch ``e`` is ``torch.randperm`` seeded by ``seed + e`` (with ``shuffle``).
        shuffle: False keeps the dataset order.
        rank, world_size: this process's shard.
    """

    def __init__(self, length: int, seed: int = 0, shuffle: bool = True, rank: int = 0, world_size: int = 1) -> None:
        if length < 1:
            raise ValueError("EpochSampler needs at least one frame")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside the world size {world_size}")
        super().__init__(range(length), num_replicas=world_size, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=True)
        self.length = int(length)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.epoch = 0
        #: Positions of the epoch's global order already trained on (by all ranks): the resume point.
        self.skip = 0
        #: ``skip`` of the iteration in progress (what a checkpoint counts from).
        self.iter_skip = 0

    def set_epoch(self, epoch: int) -> None:
        """Lightning calls this before each training epoch; a new epoch starts from its first frame."""
        if int(epoch) != self.epoch:
            self.epoch = int(epoch)
            self.skip = 0

    def order(self, epoch: int) -> list[int]:
        """[length] the global frame order of ``epoch`` (the same for every world size)."""
        if not self.shuffle:
            return list(range(self.length))
        generator = torch.Generator().manual_seed(self.seed + int(epoch))
        return torch.randperm(self.length, generator=generator).tolist()

    def __iter__(self) -> Iterator[EpochIndex]:  # type: ignore[override]
        # The order is fixed when the iterator is made, so the workers' prefetching cannot race a later set_epoch.
        remaining = self.order(self.epoch)[self.skip :]
        usable = len(remaining) // self.world_size * self.world_size
        self.iter_skip = self.skip
        epoch = self.epoch
        return iter([(i, epoch) for i in remaining[self.rank : usable : self.world_size]])

    def __len__(self) -> int:
        """Frames per rank in a whole epoch."""
        return self.length // self.world_size

    def state_dict(self, consumed_on_rank: int, epoch_done: bool) -> dict[str, Any]:
        """The resume point after this rank's loop took ``consumed_on_rank`` frames of the current iteration.

        Every rank runs the same number of batches, so rank 0's count (the one Lightning saves) holds for all.
        """
        if epoch_done:
            return {"epoch": self.epoch + 1, "consumed": 0, "length": self.length, "seed": self.seed}
        consumed = self.iter_skip + int(consumed_on_rank) * self.world_size
        return {"epoch": self.epoch, "consumed": consumed, "length": self.length, "seed": self.seed}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state.get("length", self.length)) != self.length:
            raise ValueError(
                f"the checkpoint's training loader had {state['length']} frames, this run's has {self.length}: resume "
                "with the data config the run was started with (its config.yaml), or start a new run from the "
                "checkpoint's weights (init_from=)"
            )
        self.seed = int(state.get("seed", self.seed))
        self.epoch = int(state["epoch"])
        self.skip = min(int(state["consumed"]), self.length)


class ResumableDataLoader(DataLoader):
    """A ``DataLoader`` that Lightning checkpoints: the :class:`EpochSampler`'s resume point after the batches this
    loader delivered to the training loop (batches prefetched by workers but not yet taken are not counted).

    It takes exactly ``DataLoader``'s arguments, so that Lightning can re-create it. With another sampler it
    saves an empty state and restores nothing.
    """

    def __iter__(self) -> Iterator[Any]:
        self._delivered = 0
        return _CountingIterator(super().__iter__(), self)

    def _epoch_sampler(self) -> EpochSampler | None:
        sampler = getattr(self.batch_sampler, "sampler", None)
        sampler = self.sampler if sampler is None else sampler
        return sampler if isinstance(sampler, EpochSampler) else None

    def _count(self) -> None:
        self._delivered = getattr(self, "_delivered", 0) + 1

    def state_dict(self) -> dict[str, Any]:
        sampler = self._epoch_sampler()
        if sampler is None:
            return {}
        consumed = getattr(self, "_delivered", 0) * (self.batch_size or 1)
        # Frames this rank has trained on in the epoch, including those before a resume.
        seen = sampler.iter_skip // sampler.world_size + consumed
        return sampler.state_dict(consumed, epoch_done=seen >= len(self) * (self.batch_size or 1))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sampler = self._epoch_sampler()
        if sampler is not None and state:
            sampler.load_state_dict(state)


class _CountingIterator:
    """Passes the loader's batches through and counts each one handed out."""

    def __init__(self, inner: Iterator[Any], loader: ResumableDataLoader) -> None:
        self.inner = inner
        self.loader = loader

    def __iter__(self) -> _CountingIterator:
        return self

    def __next__(self) -> Any:
        batch = next(self.inner)
        self.loader._count()
        return batch

    def __len__(self) -> int:
        return len(self.inner)  # type: ignore[arg-type]
