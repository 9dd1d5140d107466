"""Real and synthetic frame splits and the validation hold-out."""

from __future__ import annotations

import pytest

from romnistereo.data.splits import (
    REAL_SPLITS,
    DatasetSplit,
    UnknownDatasetError,
    ValidationHoldout,
    hold_out_validation,
    parse_synthetic_splits,
    real_split,
    resolve_split,
)
from romnistereo.geometry import ConfigError


@pytest.mark.parametrize(
    ("name", "n_train", "n_test", "test_first", "test_last"),
    [
        ("omnithings", 9216, 1024, 4097, 5120),
        ("omnihouse", 2048, 512, 2049, 2560),
        ("sunny", 700, 300, 701, 1000),
        ("cloudy", 700, 300, 701, 1000),
        ("sunset", 700, 300, 701, 1000),
    ],
)
def test_real_split_sizes_and_disjoint(name: str, n_train: int, n_test: int, test_first: int, test_last: int) -> None:
    split = real_split(name)
    assert len(split.train) == n_train and len(set(split.train)) == n_train
    assert len(split.test) == n_test
    assert not set(split.train) & set(split.test)
    assert (split.test[0], split.test[-1]) == (test_first, test_last)
    assert min(split.train) == 1  # 1-based


def test_omnithings_train_has_both_blocks() -> None:
    train = set(real_split("omnithings").train)
    assert {1, 4096, 5121, 10240} <= train and not {0, 4097, 5120, 10241} & train


def test_lookup_is_case_insensitive() -> None:
    assert real_split("OmniThings") is REAL_SPLITS["omnithings"]
    assert real_split(" SUNNY ") is REAL_SPLITS["sunny"]


def test_unknown_dataset_lists_known_names() -> None:
    with pytest.raises(UnknownDatasetError) as info:
        real_split("omnicity")
    msg = str(info.value)
    assert "omnicity" in msg
    for known in ("omnithings", "omnihouse", "sunny", "cloudy", "sunset"):
        assert known in msg


def test_synthetic_splits_parsed() -> None:
    doc = {"synthetic": {"splits": {"train": [[1, 3], [7, 8]], "test": [[4, 6]]}}}
    split = parse_synthetic_splits(doc, "x/config.yaml")
    assert split is not None
    assert split.train == (1, 2, 3, 7, 8) and split.test == (4, 5, 6) and split.val is None
    with_val = parse_synthetic_splits({"synthetic": {"splits": {"train": [[1, 3]], "val": [[4, 4]], "test": [[5, 6]]}}})
    assert with_val is not None and with_val.val == (4,)
    assert parse_synthetic_splits({"config": {}}) is None


@pytest.mark.parametrize(
    ("splits", "key"),
    [
        ({"train": [[1, 3]]}, "synthetic.splits.test"),
        ({"train": [[3, 1]], "test": [[4, 5]]}, "synthetic.splits.train"),
        ({"train": [[1, "a"]], "test": [[4, 5]]}, "synthetic.splits.train"),
        ({"train": [[1, 5]], "test": [[4, 6]]}, "both"),
        ({"train": [[1, 5]], "test": [[6, 7]], "extra": [[8, 8]]}, "extra"),
    ],
)
def test_malformed_synthetic_splits_name_file_and_key(splits: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_synthetic_splits({"synthetic": {"splits": splits}}, "data/synth/config.yaml")
    assert "data/synth/config.yaml" in str(info.value) and key in str(info.value)


@pytest.mark.parametrize("mode", ["tail", "every"])
def test_validation_holdout_disjoint_complete_deterministic(mode: str) -> None:
    train = real_split("omnithings").train
    holdout = ValidationHoldout(0.1, mode)  # type: ignore[arg-type]
    rest, val = hold_out_validation(train, holdout)
    assert not set(rest) & set(val)
    assert set(rest) | set(val) == set(train)
    assert 900 <= len(val) <= 1000
    assert hold_out_validation(list(reversed(train)), holdout) == (rest, val)  # order-independent, no RNG


def test_tail_holdout_is_last_block() -> None:
    rest, val = hold_out_validation(real_split("sunny").train, ValidationHoldout(0.1, "tail"))
    assert val == tuple(range(631, 701)) and rest == tuple(range(1, 631))


def test_every_holdout_spreads_out() -> None:
    rest, val = hold_out_validation(range(1, 21), ValidationHoldout(0.25, "every"))
    assert val == (4, 8, 12, 16, 20) and len(rest) == 15


def test_holdout_edge_cases() -> None:
    assert hold_out_validation([1, 2, 3], ValidationHoldout(0.0)) == ((1, 2, 3), ())
    assert hold_out_validation([5], ValidationHoldout(0.5)) == ((5,), ())
    rest, val = hold_out_validation([1, 2], ValidationHoldout(0.9))
    assert rest and val  # always keeps at least one training frame
    with pytest.raises(ValueError):
        ValidationHoldout(1.0)


def test_resolve_split_keeps_test_out_of_validation() -> None:
    split = real_split("omnihouse")
    train, val = resolve_split("train", split), resolve_split("val", split)
    test, full = resolve_split("test", split), resolve_split("TRAIN_FULL", split)
    assert set(train) | set(val) == set(full) == set(split.train)
    assert not (set(train) | set(val)) & set(test)
    assert test == split.test
    with pytest.raises(ValueError, match="unknown split"):
        resolve_split("valid", split)


def test_explicit_val_part_is_used() -> None:
    split = DatasetSplit("s", train=(1, 2, 3), test=(6,), val=(4, 5))
    assert resolve_split("val", split) == (4, 5)
    assert resolve_split("train", split) == (1, 2, 3)
    assert resolve_split("train_full", split) == (1, 2, 3, 4, 5)
    with pytest.raises(ValueError, match="both"):
        DatasetSplit("s", train=(1, 2), test=(2,))
