"""The synthetic DataModule renders a missing preset through the renderer its data config names, into the cache
folder keyed by the generator's arguments and version, with the bytes romni-synth writes."""

from __future__ import annotations

import filecmp
import hashlib
import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from romnistereo.apps.common import register_resolvers
from romnistereo.data.datamodule import SyntheticDataModule
from romnistereo.synth import GENERATOR_VERSION, PresetRenderer, generate_dataset

from conftest import CONF

SYNTHETIC_CONFIGS = sorted(p.stem for p in (CONF / "data").glob("synthetic*.yaml"))


def _compose(*overrides: str):  # noqa: ANN202
    register_resolvers()
    with initialize_config_dir(str(CONF), version_base="1.3"):
        return compose("train", overrides=list(overrides))


@pytest.mark.parametrize("name", SYNTHETIC_CONFIGS)
def test_every_synthetic_config_names_the_preset_renderer(name: str, tmp_path: Path) -> None:
    dm = instantiate(_compose(f"data={name}", f"paths.cache_dir={tmp_path}").data)
    assert isinstance(dm, SyntheticDataModule) and isinstance(dm.renderer, PresetRenderer)
    assert dm.renderer.version == GENERATOR_VERSION


def test_the_cache_folder_is_keyed_by_the_generator_arguments(tmp_path: Path) -> None:
    """``<cache>/synthetic/<preset>-<sha256 of the arguments and version>``: earlier runs' caches stay valid."""
    dm = instantiate(_compose(f"paths.cache_dir={tmp_path}", "data=synthetic").data)
    args = {"preset": "sunny", "frames": dm.frames, "seed": dm.synth_seed, "scale": dm.scale, "gt_width": dm.gt_width,
            "version": GENERATOR_VERSION}
    digest = hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()[:12]
    assert dm.dataset_dir("sunny") == tmp_path / "synthetic" / f"sunny-{digest}"


def test_a_missing_preset_is_rendered_as_romni_synth_renders_it(tmp_path: Path) -> None:
    cfg = _compose(f"paths.cache_dir={tmp_path / 'cache'}", "data=synthetic", "data.train_sets=[omnithings]",
                   "data.test_sets=[omnithings]", "data.frames=2", "data.scale=0.0625", "data.equirect_size=[16,64]",
                   "data.num_invdepth=8", "data.val_fraction=0", "data.num_workers=0")
    dm = instantiate(cfg.data)
    dm.prepare_data()
    rendered = dm.dataset_dir("omnithings")
    assert (rendered / "config.yaml").is_file()
    assert [p.name for p in rendered.parent.iterdir()] == [rendered.name]  # no temporary folder left behind
    reference = generate_dataset(preset="omnithings", out=tmp_path / "reference", frames=2, seed=0, scale=0.0625,
                                 gt_width=64).path
    files = sorted(str(p.relative_to(reference)) for p in reference.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(rendered)) for p in rendered.rglob("*") if p.is_file())
    _, mismatch, errors = filecmp.cmpfiles(reference, rendered, files, shallow=False)
    assert not mismatch and not errors, (mismatch, errors)
    dm.setup("test")
    assert len(dm.datasets("test")[0]) == 1  # the generator's split: frame 2


def test_the_datamodule_needs_a_renderer(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match="renderer"):
        SyntheticDataModule(cache_dir=tmp_path)  # type: ignore[call-arg]


def test_the_reader_looks_for_ground_truth_where_the_writer_puts_it() -> None:
    from romnistereo import formats
    from romnistereo.data import omnimvs

    assert omnimvs.DEFAULT_GT_FMT == formats.DEFAULT_GT_FMT == formats.GT_DIR_FMT + "/%05d.tiff"
