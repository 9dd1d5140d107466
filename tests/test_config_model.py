"""The model config groups compose through Hydra and build the intended networks.

The model group is composed on its own (``+model=romnistereo`` without a primary config) so that these
tests do not depend on the other groups of ``train.yaml``; ``test_train_config_selects_this_model``
checks that the primary config composes the same model node.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException
from omegaconf import DictConfig, OmegaConf

from romnistereo.training.network import build_network
from romnistereo.accel.recompute import recompute_level
from romnistereo.model import AdaptiveContext, AllWeighting, Interleaving, OppositeAdaptive, RomniStereo, ZeroContext

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
TINY = ["model.base_channel=2", "model.num_invdepth=16", "model.iters=1"]
GENERATOR_CHOICES = sorted(p.stem for p in (CONF_DIR / "model" / "volume_generator").glob("*.yaml"))
CONTEXT_CHOICES = sorted(p.stem for p in (CONF_DIR / "model" / "context").glob("*.yaml"))


@pytest.fixture
def hydra_conf() -> Iterator[None]:
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        yield


def compose_model(overrides: list[str] | None = None) -> DictConfig:
    # model.num_invdepth may interpolate ${data.num_invdepth}: stand in for the data group with N = 192.
    return compose(config_name=None, overrides=["+model=romnistereo", "+data.num_invdepth=192", *(overrides or [])])


def build(overrides: list[str]) -> tuple[DictConfig, RomniStereo]:
    cfg = compose_model(TINY + overrides)
    model, _ = build_network(cfg.model)
    assert isinstance(model, RomniStereo)
    return cfg, model


def test_choices_exist() -> None:
    assert GENERATOR_CHOICES == ["all_weighting", "interleaving", "opposite_adaptive"]
    assert CONTEXT_CHOICES == ["adaptive", "zero"]


@pytest.mark.parametrize("context", CONTEXT_CHOICES)
@pytest.mark.parametrize("generator", GENERATOR_CHOICES)
def test_every_choice_builds_and_runs(hydra_conf: None, generator: str, context: str) -> None:
    _, model = build([f"model/volume_generator={generator}", f"model/context={context}"])
    expected_gen = {"all_weighting": AllWeighting, "interleaving": Interleaving, "opposite_adaptive": OppositeAdaptive}
    assert type(model.volume_gen) is expected_gen[generator]
    assert type(model.context) is {"adaptive": AdaptiveContext, "zero": ZeroContext}[context]
    assert model.base_channel == 2 and model.num_invdepth == 16 and model.iters == 1
    out = model(torch.randn(1, 4, 1, 16, 20), torch.rand(4, 2, 8, 8, 2) * 2 - 1)
    assert len(out) == 1 and out[0].shape == (1, 1, 4, 16)


def test_defaults_are_the_official_full_model(hydra_conf: None) -> None:
    cfg = compose_model()
    assert cfg.model.base_channel == 4 and cfg.model.iters == 12 and cfg.model.num_invdepth == 192
    assert cfg.model.corr_levels == 4 and cfg.model.corr_radius == 4
    assert cfg.model.mixed_precision is False and cfg.model.seam_padding == "zeros"
    model, _ = build_network(cfg.model)
    assert sum(p.numel() for p in model.parameters()) == 283_530  # the official RomniStereo_4


ABLATION_ROWS = {
    "opposite interleaving": ["model/volume_generator=interleaving"],
    "all-weighting": ["model/volume_generator=all_weighting"],
    "w/o grid embedding": ["model.volume_generator.grid_embedding=false"],
    "w/o adaptive context": ["model/context=zero"],
    "full model": [],
}


@pytest.mark.parametrize("row", list(ABLATION_ROWS))
def test_ablation_rows(hydra_conf: None, row: str) -> None:
    _, model = build(ABLATION_ROWS[row])
    gen, ctx = model.volume_gen, model.context
    if row == "opposite interleaving":
        assert isinstance(gen, Interleaving) and isinstance(ctx, AdaptiveContext)
    elif row == "all-weighting":
        assert isinstance(gen, AllWeighting) and not gen.grid_embedding and isinstance(ctx, AdaptiveContext)
    elif row == "w/o grid embedding":
        assert isinstance(gen, OppositeAdaptive) and not gen.grid_embedding and isinstance(ctx, AdaptiveContext)
        assert gen.reference_mapping.linear1.weight.shape[1] == 2 * 2
    elif row == "w/o adaptive context":
        assert isinstance(gen, OppositeAdaptive) and gen.grid_embedding and isinstance(ctx, ZeroContext)
    else:
        assert isinstance(gen, OppositeAdaptive) and gen.grid_embedding and isinstance(ctx, AdaptiveContext)
        assert ctx.zero_beyond_last_plane and gen.reference_mapping.linear1.weight.shape[1] == 2 * 2 + 4


def test_model_level_flags_reach_the_parts(hydra_conf: None) -> None:
    _, model = build(["model.zero_beyond_last_plane=false", "model.seam_padding=circular"])
    assert model.context.zero_beyond_last_plane is False
    assert model.update_block.gru.convz.seam_padding == "circular"
    # Training memory: one config key, 'light' by default.
    assert recompute_level(build([])[1]) == "light"
    assert recompute_level(build(["model.recompute=all"])[1]) == "all"
    with pytest.raises(ValueError, match=r"model\.recompute must be one of none, light, cheap, all.*'most'"):
        build(["model.recompute=most"])


def test_deprecated_memory_flags_keep_their_meaning(hydra_conf: None) -> None:
    """Run configs written before ``model.recompute`` (checkpoint_updates / recompute_cheap) still build, with the
    level each flag meant and a warning that names the new key; a non-boolean flag names its key."""
    for flags, level in ((["false", "false"], "none"), (["false", "true"], "cheap"), (["true", "false"], "all"),
                         (["true", "true"], "all")):
        with pytest.warns(DeprecationWarning, match=f"model.recompute={level}"):
            _, model = build([f"+model.checkpoint_updates={flags[0]}", f"+model.recompute_cheap={flags[1]}"])
        assert recompute_level(model) == level
    with pytest.raises(ValueError, match=r"model\.recompute_cheap must be true or false, got 'maybe'"):
        build(["+model.recompute_cheap=maybe"])


def test_unknown_choice_lists_options(hydra_conf: None) -> None:
    with pytest.raises(MissingConfigException) as err:
        compose_model(["model/volume_generator=foo"])
    msg = str(err.value)
    assert "foo" in msg and all(choice in msg for choice in GENERATOR_CHOICES)


def test_train_config_selects_this_model(hydra_conf: None) -> None:
    overrides = ["model/volume_generator=interleaving", "model/context=zero"]
    try:
        # experiment=pretrain: the default experiment (the CPU main job) sets model.iters for its budget.
        cfg = compose(config_name="train", overrides=[*overrides, "experiment=pretrain"])
    except MissingConfigException as err:
        if "model/" in str(err).split("\n")[0]:
            raise
        pytest.skip(f"conf/train.yaml does not compose yet (outside the model group): {str(err).splitlines()[0]}")
    unresolved = OmegaConf.to_container(cfg.model, resolve=False)
    assert unresolved == OmegaConf.to_container(compose_model(overrides).model, resolve=False)
    model, _ = build_network(cfg.model, base_channel=2)
    assert isinstance(model.volume_gen, Interleaving) and isinstance(model.context, ZeroContext)
    assert model.num_invdepth == cfg.model.num_invdepth
