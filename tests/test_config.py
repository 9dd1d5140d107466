"""Every config group choice and experiment composes, and the composed configs mean what they say."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from hydra.utils import instantiate

from romnistereo.apps.common import register_resolvers

from conftest import CONF


def choices(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml") if not p.stem.startswith("_"))


def compose_train(*overrides: str):  # noqa: ANN201
    register_resolvers()
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=list(overrides))


@pytest.mark.parametrize("group", ["data", "trainer", "logger", "callbacks", "experiment", "module", "paths"])
def test_every_choice_composes(group: str) -> None:
    names = choices(group)
    assert names, f"no configs in conf/{group}"
    for name in names:
        cfg = compose_train(f"{group}={name}")
        # Resolve everything but what needs a running Hydra job (the run folder).
        cfg.paths.run_dir = "/tmp/romni-run"
        for key in ("data", "trainer", "module", "model"):
            assert cfg[key] is not None
        resolved = {k: cfg[k] for k in ("data", "trainer", "module", "model", "logger", "callbacks")}
        for node in resolved.values():
            if node is not None:
                # to_container with resolve=True raises on a broken interpolation
                from omegaconf import OmegaConf

                OmegaConf.to_container(node, resolve=True)


def test_real_data_configs_use_their_splits_and_root(tmp_path: Path) -> None:
    for name in ["omnithings", "omnihouse", "sunny", "cloudy", "sunset"]:
        cfg = compose_train(f"data={name}", f"paths.data_root={tmp_path}")
        assert list(cfg.data.train_sets) == [name]
        assert list(cfg.data.test_sets) == ["omnithings", "omnihouse", "sunny", "cloudy", "sunset"]
        assert cfg.data.root == str(tmp_path)
        assert list(cfg.data.equirect_size) == [160, 640] and cfg.data.num_invdepth == 192
        assert cfg.model.num_invdepth == 192
    cfg = compose_train("data=omnihouse_sunny")
    assert list(cfg.data.train_sets) == ["omnihouse", "sunny"]


def test_experiments_follow_the_paper() -> None:
    pre = compose_train("experiment=pretrain")
    assert pre.trainer.max_epochs == 30 and list(pre.data.train_sets) == ["omnithings"] and pre.stage == "pretrain"
    fine = compose_train("experiment=finetune")
    assert fine.trainer.max_epochs == 15 and list(fine.data.train_sets) == ["omnihouse", "sunny"]
    assert fine.init_from == "latest:pretrain"
    assert pre.module.lr == 5e-4 and pre.module.weight_decay == 1e-5 and pre.trainer.gradient_clip_val == 1.0


# The keys conf/profile/synthetic.yaml sets from measurement (BENCHMARKS.md, "Synthetic ablation budget").
_PROFILE_KEYS = ("data.scale", "data.equirect_size", "data.num_invdepth", "model.iters", "model.recompute",
                 "model.encoder_centred_init", "module.lr", "module.schedule_steps", "module.pct_start")


@pytest.mark.parametrize("stage", ["pretrain", "finetune"])
def test_synthetic_experiments_train_with_the_profile_choices(stage: str) -> None:
    """The README's quick chain trains at the profile's size and with its rate, warm-up and init, only shorter."""
    from omegaconf import OmegaConf

    quick = compose_train(f"experiment=synthetic_{stage}")
    profile = compose_train("profile=synthetic", f"stage={stage}")
    for key in _PROFILE_KEYS:
        assert OmegaConf.select(quick, key) == OmegaConf.select(profile, key), key
    assert list(quick.data.train_sets) == list(profile.data.train_sets) and quick.stage == stage
    assert 0 < quick.trainer.max_steps <= profile.trainer.max_steps and quick.trainer.max_epochs == -1


def test_datamodule_instantiates_from_config(tmp_path: Path) -> None:
    cfg = compose_train("data=sunny", f"paths.data_root={tmp_path}")
    dm = instantiate(cfg.data)
    assert dm.train_sets == ["sunny"] and dm.root == tmp_path and dm.test_names[0] == "omnithings"


def test_unknown_choice_lists_the_options() -> None:
    with pytest.raises(ConfigCompositionException) as err:
        compose_train("data=omnimars")
    assert "omnithings" in str(err.value) and "synthetic" in str(err.value)


def test_wandb_is_offline_unless_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("WANDB_MODE", raising=False)
    cfg = compose_train("logger=wandb")
    cfg.paths.run_dir = "/tmp/x"
    assert cfg.logger.wandb.offline is True
