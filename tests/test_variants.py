"""The variant a run records is read off its model: a conf/variant name only for an exact match, else custom."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from romnistereo.apps.common import register_resolvers
from romnistereo.training.run import save_run_config
from romnistereo.training.variants import (
    CUSTOM,
    builtin_variant_models,
    describe_part,
    identify_variant,
    recorded_variant,
)

from conftest import VARIANT_MODELS

CONF = Path(__file__).resolve().parents[1] / "conf"


def compose_train(*overrides: str) -> DictConfig:
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=list(overrides))


def test_builtin_variants_compose_to_their_model_parts() -> None:
    refs = builtin_variant_models()
    assert refs == {name: {"volume_generator": generator,
                           "context": {"_target_": f"romnistereo.model.{context}", "_partial_": True}}
                    for name, (generator, context) in VARIANT_MODELS.items()}


@pytest.mark.parametrize("overrides, expected", [
    (["variant=full"], "full"),
    (["variant=interleaving"], "interleaving"),
    (["variant=all_weighting"], "all_weighting"),
    (["variant=no_grid_embedding"], "no_grid_embedding"),
    (["variant=zero_context"], "zero_context"),
    # The model, not the variant key, decides: the full variant with the model of another row is that row.
    (["variant=full", "model/volume_generator=interleaving"], "interleaving"),
    (["variant=full", "model.volume_generator.grid_embedding=false"], "no_grid_embedding"),
    (["variant=full", "model/context=zero"], "zero_context"),
    # Keys no variant sets are the recipe's, not the variant's.
    (["variant=zero_context", "model.base_channel=8", "model.iters=3"], "zero_context"),
])
def test_variant_from_the_composed_model(overrides: list[str], expected: str) -> None:
    cfg = compose_train(*overrides)
    assert identify_variant(cfg.model, builtin_variant_models()) == {"variant": expected}


def test_a_model_of_no_variant_is_custom_with_its_parts_named() -> None:
    refs = builtin_variant_models()
    # Interleaving with a zero context is no row of the paper's ablation.
    cfg = compose_train("variant=zero_context", "model/volume_generator=interleaving")
    assert identify_variant(cfg.model, refs) == {
        "variant": CUSTOM, "variant_detail": {"volume_generator": "romnistereo.model.Interleaving",
                                              "context": "romnistereo.model.ZeroContext"}}
    # A user's own generator class, with the full model's other settings.
    cfg = compose_train("model.volume_generator._target_=mypkg.gens.MyGenerator")
    record = identify_variant(cfg.model, refs)
    assert record["variant"] == CUSTOM
    assert record["variant_detail"] == {"volume_generator": "mypkg.gens.MyGenerator(grid_embedding=True)",
                                        "context": "romnistereo.model.AdaptiveContext"}
    # One extra argument is enough.
    cfg = compose_train("+model.context.scale=2.0")
    detail = identify_variant(cfg.model, refs)["variant_detail"]
    assert detail["context"] == "romnistereo.model.AdaptiveContext(scale=2.0)"


def test_describe_part() -> None:
    assert describe_part(None) == "none"
    assert describe_part({"_target_": "a.B", "_partial_": True, "y": 1, "x": "s"}) == "a.B(x='s', y=1)"
    assert describe_part({"x": 1}) == "{x=1}"


def test_recorded_variant_logs_when_the_key_disagrees(caplog: pytest.LogCaptureFixture) -> None:
    cfg = compose_train("variant=zero_context", "model/volume_generator=interleaving")
    with caplog.at_level("WARNING"):
        record = recorded_variant(cfg.model, "zero_context")
    assert record["variant"] == CUSTOM
    assert "variant=zero_context, but the model is none of conf/variant" in caplog.text
    assert "romnistereo.model.Interleaving" in caplog.text


@pytest.mark.parametrize("overrides, variant, detail", [
    (["model.volume_generator._target_=mypkg.gens.MyGenerator"], CUSTOM,
     {"volume_generator": "mypkg.gens.MyGenerator(grid_embedding=True)",
      "context": "romnistereo.model.AdaptiveContext"}),
    (["variant=zero_context", "model/volume_generator=interleaving"], CUSTOM,
     {"volume_generator": "romnistereo.model.Interleaving", "context": "romnistereo.model.ZeroContext"}),
    (["variant=all_weighting"], "all_weighting", None),
])
def test_saved_run_config_records_the_model_variant(tmp_path: Path, overrides: list[str], variant: str,
                                                    detail: dict[str, str] | None) -> None:
    register_resolvers()
    cfg = compose_train(f"paths.run_dir={tmp_path / 'run'}", f"paths.data_root={tmp_path}", "logger=csv", *overrides)
    save_run_config(cfg, tmp_path / "run", None)
    saved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert saved["variant"] == variant
    assert saved.get("variant_detail") == detail
