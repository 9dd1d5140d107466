"""Which frames the DataModules train and validate on, the shared sweep grids, and the data recipe record."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from romnistereo.apps.common import register_resolvers
from romnistereo.data.datamodule import OmniMVSDataModule

from conftest import CONF, TINY_EQUI, TINY_N

TRAIN = tuple(range(1, 11))  # tiny_dataset(frames=12, test=2): train 1-10, test 11-12


def _dm(root: Path, train: tuple[str, ...] = ("tiny",), **kwargs: Any) -> OmniMVSDataModule:
    options: dict[str, Any] = {"equirect_size": TINY_EQUI, "num_invdepth": TINY_N, "num_workers": 0}
    return OmniMVSDataModule(root, list(train), ["tiny"], **(options | kwargs))


def _frames(dm: OmniMVSDataModule, split: str) -> list[tuple[int, ...]]:
    return [ds.frames for ds in dm.datasets(split)]


def test_by_default_every_train_frame_is_trained_on_and_validation_reuses_a_few(
    tiny_dataset: Callable[..., Path],
) -> None:
    dm = _dm(tiny_dataset(frames=12, test=2).parent, max_val_frames=3, augment=True)
    assert dm.val_source == "train_subset"
    assert _frames(dm, "train") == [TRAIN]
    assert _frames(dm, "val") == [(2, 6, 9)]  # evenly spaced over the train split
    assert not dm.datasets("val")[0].options.augment
    assert dm.val_names == ["tiny_train"]  # logged as val/tiny_train/...
    assert "validation on training frames" in dm.val_description() and "tiny 3" in dm.val_description()
    assert "validation frames" not in dm.recipe_deviations()


def test_val_fraction_holds_frames_out_of_training(tiny_dataset: Callable[..., Path]) -> None:
    dm = _dm(tiny_dataset(frames=12, test=2).parent, val_fraction=0.2, max_val_frames=None)
    assert dm.val_source == "held_out" and dm.val_names == ["tiny"]
    (train,), (val,) = _frames(dm, "train"), _frames(dm, "val")
    assert not set(train) & set(val) and sorted(train + val) == list(TRAIN)
    assert "held out of training" in dm.val_description()
    assert "validation frames" in dm.recipe_deviations()


@pytest.mark.parametrize("fraction", [0.0, 0.3])
def test_validation_never_uses_test_frames(tiny_dataset: Callable[..., Path], fraction: float) -> None:
    dm = _dm(tiny_dataset(frames=12, test=2).parent, val_fraction=fraction, max_val_frames=None)
    assert not set(dm.datasets("val")[0].frames) & set(dm.datasets("test")[0].frames)


def test_max_val_frames_zero_turns_validation_off(tiny_dataset: Callable[..., Path]) -> None:
    dm = _dm(tiny_dataset(frames=12, test=2).parent, max_val_frames=0)
    assert dm.val_source == "none" and dm.val_names == [] and dm.datasets("val") == []


def test_shared_grids_first_sweeps_every_training_frame_with_the_first_sets_grids(
    tiny_dataset: Callable[..., Path],
) -> None:
    root = tiny_dataset("tiny", frames=6, test=2).parent
    tiny_dataset("tiny2", frames=6, test=2, seed=1)
    own = _dm(root, ("tiny", "tiny2"), val_fraction=0.0, max_val_frames=0)
    assert {(b["dataset"][0], b["grids"][0]) for b in own.train_dataloader()} == {("tiny", "tiny"), ("tiny2", "tiny2")}
    assert own.recipe_deviations() == ["data", "grids"]
    shared = _dm(root, ("tiny", "tiny2"), shared_grids="first", max_val_frames=None)
    assert {(b["dataset"][0], b["grids"][0]) for b in shared.train_dataloader()} == {("tiny", "tiny"), ("tiny2", "tiny")}
    assert {s["grids"] for ds in shared.datasets("val") for s in ds} == {"tiny", "tiny2"}  # evaluation: own grids
    assert "grids" not in shared.recipe_deviations()
    with pytest.raises(ValueError, match="data.shared_grids"):
        _dm(root, shared_grids="all")


def test_a_bad_val_fraction_names_the_key(tiny_dataset: Callable[..., Path]) -> None:
    with pytest.raises(ValueError, match="data.val_fraction"):
        _dm(tiny_dataset().parent, val_fraction=1.5)


def _data_config(*overrides: str) -> OmniMVSDataModule:
    register_resolvers()
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides))
    return instantiate(cfg.data)  # the constructor reads no files


def test_the_real_data_configs_follow_the_paper_except_for_the_finetune_grids() -> None:
    assert _data_config("data=omnithings").recipe_deviations() == []
    assert _data_config("data=omnihouse_sunny").recipe_deviations() == ["grids"]
    assert _data_config("data=omnihouse_sunny", "data.shared_grids=first").recipe_deviations() == []
    assert _data_config("data=omnithings", "data.val_fraction=0.05").recipe_deviations() == ["validation frames"]
    assert _data_config("data=omnithings", "data.max_train_frames=100").recipe_deviations() == ["data"]
    assert _data_config("data=omnithings", "data.augment=false").recipe_deviations() == ["data"]
    assert _data_config("data=omnithings", "data.train_sets=[sunny]").recipe_deviations() == []  # stage's choice
    assert _data_config("data=sunset").recipe_deviations() == ["data"]  # a test set only, in the paper
    assert _data_config("data=omnithings").val_source == "train_subset"


def test_the_synthetic_configs_hold_validation_out_and_are_not_the_papers_data() -> None:
    dm = _data_config("data=synthetic")
    assert dm.val_source == "held_out"
    assert dm.recipe_deviations() == ["data", "validation frames"]
