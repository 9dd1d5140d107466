"""The sweep configs in sweeps/: they compose, expand to the expected jobs, and refuse multirun + multi-process DDP."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, ListConfig, OmegaConf

from romnistereo.apps.common import register_resolvers

from conftest import CONF, TINY_EQUI, TINY_N

REPO = CONF.parent
SWEEPS = REPO / "sweeps"
ALL_FIVE = ["omnithings", "omnihouse", "sunny", "cloudy", "sunset"]
VARIANT_MODELS = {  # variant -> (volume generator class, grid embedding, context class)
    "interleaving": ("Interleaving", None, "AdaptiveContext"),
    "all_weighting": ("AllWeighting", False, "AdaptiveContext"),
    "no_grid_embedding": ("OppositeAdaptive", False, "AdaptiveContext"),
    "zero_context": ("OppositeAdaptive", True, "ZeroContext"),
    "full": ("OppositeAdaptive", True, "AdaptiveContext"),
}


def compose_sweep(name: str, *overrides: str, hydra_cfg: bool = False) -> DictConfig:
    """Compose a sweep file as ``romni-train --config-dir sweeps --config-name NAME`` does (sweeps/ before conf/)."""
    register_resolvers()
    with initialize_config_dir(str(SWEEPS), version_base="1.3"):
        return compose(name, overrides=[f"hydra.searchpath=[file://{CONF}]", *overrides],
                       return_hydra_config=hydra_cfg)


def sweep_jobs(name: str, *overrides: str) -> list[list[str]]:
    """The jobs Hydra's basic sweeper makes of the file's ``hydra.sweeper.params`` (no job is run)."""
    cfg = compose_sweep(name, *overrides, hydra_cfg=True)
    params = [f"{k}={v}" for k, v in cfg.hydra.sweeper.params.items()]
    (batch,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(params), None)
    return batch


def resolved(cfg: DictConfig, key: str) -> Any:
    """The value at ``key`` with interpolations resolved, as plain Python."""
    node = OmegaConf.select(cfg, key)
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, (DictConfig, ListConfig)) else node


PROFILES = {
    # profile -> (data module, pretrain (epochs, steps), finetune (epochs, steps), trainer accelerator, iterations)
    "real": ("OmniMVSDataModule", (30, -1), (15, -1), "gpu", 12),
    "synthetic": ("SyntheticDataModule", (-1, 1600), (-1, 500), "cpu", 6),
}


def _schedule(cfg: DictConfig) -> tuple[int, int]:
    return int(cfg.trainer.max_epochs), int(resolved(cfg, "trainer.max_steps"))


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_ablation_expands_to_the_five_rows(profile: str) -> None:
    module, schedule, _, accelerator, iters = PROFILES[profile]
    jobs = sweep_jobs("ablation", f"profile={profile}")
    assert jobs == [[f"variant={v}", f"seed={seed}"] for v in VARIANT_MODELS for seed in (0, 1, 2)]
    for override, seed_override in jobs:
        variant = override.split("=", 1)[1]
        cfg = compose_sweep("ablation", f"profile={profile}", override, seed_override)
        assert cfg.seed == int(seed_override.split("=")[1])
        target, grid, context = VARIANT_MODELS[variant]
        assert cfg.variant == variant
        assert cfg.model.volume_generator._target_ == f"romnistereo.model.{target}"
        assert cfg.model.volume_generator.get("grid_embedding") == grid
        assert cfg.model.context._target_ == f"romnistereo.model.{context}"
        assert cfg.model.base_channel == 4 and cfg.model.iters == iters
        assert cfg.data._target_ == f"romnistereo.data.datamodule.{module}"
        assert resolved(cfg, "data.train_sets") == ["omnithings"]
        assert resolved(cfg, "data.test_sets") == ["omnithings", "omnihouse", "sunny"]
        assert _schedule(cfg) == schedule and cfg.trainer.accelerator == accelerator
        assert (cfg.task_name, cfg.stage, cfg.group, cfg.init_from) == ("ablation", "pretrain", "ablation", None)
        assert resolved(cfg, "tags") == ["ablation", variant, "C=4", "pretrain"]
        wandb = {k: resolved(cfg, f"logger.wandb.{k}") for k in ("group", "job_type", "tags", "name")}
        assert wandb == {"group": "ablation", "job_type": "pretrain", "tags": ["ablation", variant, "C=4", "pretrain"],
                         "name": f"ablation-{variant}-C4"}


@pytest.mark.parametrize("profile", sorted(PROFILES))
@pytest.mark.parametrize("stage", ["pretrain", "finetune"])
def test_main_table_expands_per_c(profile: str, stage: str) -> None:
    module, pre_schedule, fine_schedule, accelerator, _ = PROFILES[profile]
    name = f"main_table_{stage}"
    jobs = sweep_jobs(name, f"profile={profile}")
    assert jobs == [[f"model.base_channel={c}"] for c in (4, 8, 32, 64)]
    for (override,) in jobs:
        channels = int(override.split("=", 1)[1])
        cfg = compose_sweep(name, f"profile={profile}", override)
        assert cfg.variant == "full" and cfg.model.base_channel == channels
        assert cfg.model.volume_generator.grid_embedding is True
        assert cfg.data._target_ == f"romnistereo.data.datamodule.{module}"
        assert resolved(cfg, "data.test_sets") == ALL_FIVE
        assert cfg.trainer.accelerator == accelerator
        assert cfg.task_name == f"main_table_{stage}_C{channels}" and cfg.stage == stage
        assert cfg.group == "main_table"
        assert resolved(cfg, "tags") == ["main_table", "full", f"C={channels}", stage]
        assert resolved(cfg, "logger.wandb.job_type") == stage
        if stage == "pretrain":
            assert resolved(cfg, "data.train_sets") == ["omnithings"] and _schedule(cfg) == pre_schedule
            assert cfg.init_from is None
        else:
            assert resolved(cfg, "data.train_sets") == ["omnihouse", "sunny"] and _schedule(cfg) == fine_schedule
            # The finetune job of C and seed finds the newest finished pretrain run of the same C and seed.
            assert resolved(cfg, "init_from") == f"latest:main_table_pretrain_C{channels}:seed=0"


def test_real_profile_reads_the_data_root(tmp_path: Path) -> None:
    cfg = compose_sweep("main_table_pretrain", f"paths.data_root={tmp_path}")
    assert cfg.data.root == str(tmp_path) and list(cfg.data.equirect_size) == [160, 640]
    assert cfg.data.num_invdepth == 192 and cfg.profile.name == "real"


def test_each_job_writes_under_its_own_task(tmp_path: Path) -> None:
    # Hydra resolves hydra.sweep.dir per job: the C8 job of the pretrain sweep lands under main_table_pretrain_C8/,
    # where latest:main_table_pretrain_C8 looks.
    cfg = compose_sweep("main_table_pretrain", "model.base_channel=8", f"paths.runs_dir={tmp_path}", hydra_cfg=True)
    assert str(cfg.hydra.sweep.dir).startswith(f"{tmp_path}/main_table_pretrain_C8/multirun/")


def test_synthetic_profile_alone_follows_the_stage() -> None:
    register_resolvers()
    with initialize_config_dir(str(CONF), version_base="1.3"):
        fine = compose("train", overrides=["experiment=finetune", "profile=synthetic"])
        plain = compose("train", overrides=["profile=synthetic"])
    assert list(fine.data.train_sets) == ["omnihouse", "sunny"] and _schedule(fine) == (-1, 500)
    assert list(plain.data.train_sets) == ["omnithings"] and _schedule(plain) == (-1, 1600)
    # The pretrain's longer warm-up (the ConvGRU saturates under the paper's 1 % at this rate); a fine-tune's is the
    # paper's.
    assert resolved(plain, "module.pct_start") == 0.05 and resolved(fine, "module.pct_start") == 0.01
    # The centred init of the extractor's last kernel, for every stage of the profile.
    assert plain.model.encoder_centred_init is True and fine.model.encoder_centred_init is True


def _romni_train() -> list[str]:
    # The console script next to this interpreter (the exact command of sweeps/README.md), else the module.
    script = Path(sys.executable).with_name("romni-train")
    found = str(script) if script.is_file() else shutil.which("romni-train")
    return [found] if found else [sys.executable, "-m", "romnistereo.apps.train"]


def _tiny_overrides(root: Path) -> list[str]:
    return [f"paths.data_root={root}", f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]",
            f"data.num_invdepth={TINY_N}", "data.num_workers=0", "data.augment=false", "data.val_fraction=0.25",
            "data.max_val_frames=null", "model.iters=2", "trainer=cpu", "precision=fp32", "trainer.max_epochs=1",
            "callbacks=minimal", "trainer.enable_model_summary=false"]


def test_multirun_with_ddp_stops_at_once(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    root = tiny_dataset("omnithings").parent
    cmd = [*_romni_train(), "-m", "--config-dir", "sweeps", "--config-name", "ablation", *_tiny_overrides(root),
           "data.test_sets=[omnithings]", "trainer=ddp_cpu", "trainer.devices=2", "variant=full,interleaving",
           "seed=0"]
    start = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=180,
                          env={**os.environ, "HYDRA_FULL_ERROR": "0"})
    elapsed = time.monotonic() - start
    output = proc.stdout + proc.stderr
    assert proc.returncode != 0, output
    assert "would re-launch the whole sweep from every rank" in output, output[-3000:]
    # The sweep was launched once (no rank re-ran it) and no job trained.
    assert output.count("Launching 2 jobs locally") == 1, output[-3000:]
    runs = Path(os.environ["ROMNI_RUNS_DIR"])
    assert not list(runs.glob("**/checkpoints")) and not list(runs.glob("**/metrics.json"))
    assert elapsed < 120, f"took {elapsed:.0f} s"


@pytest.mark.slow
def test_main_table_sweeps_chain_pretrain_to_finetune(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    """Both main-table sweeps, unchanged but for sizes, on tiny stand-ins of the five datasets; then the report."""
    for name in ALL_FIVE:
        root = tiny_dataset(name).parent
    extra = [*_tiny_overrides(root), "model.base_channel=4,8"]
    for stage in ("pretrain", "finetune"):
        cmd = [*_romni_train(), "-m", "--config-dir", "sweeps", "--config-name", f"main_table_{stage}", *extra]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    runs = Path(os.environ["ROMNI_RUNS_DIR"])
    for channels in (4, 8):
        (fine,) = runs.glob(f"main_table_finetune_C{channels}/multirun/*/*/config.yaml")
        lineage = yaml.safe_load(fine.read_text())["lineage"]
        assert f"/main_table_pretrain_C{channels}/" in lineage["parent_run_dir"]
        assert lineage["parent_config"]["model"]["base_channel"] == channels

    from romnistereo.report.cli import build_report

    report = build_report([runs], tmp_path / "report")
    assert [r.status for r in report.runs] == ["finished"] * 4
    for run in report.runs:
        assert run.wandb is not None and run.wandb.group == "main_table" and run.wandb.job_type == run.stage
    main_table = report.tables[1]
    assert {row.key: row.n for row in main_table.rows if row.n} == {"C4-pretrain": 1, "C8-pretrain": 1,
                                                                    "C4-finetune": 1, "C8-finetune": 1}


def test_lr_search_minimises_the_objective(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    """sweeps/lr_search.yaml, unchanged but for sizes: Optuna proposes rates in its interval, each job returns its
    validation MAE, and the reported best is the lowest of the trials' last logged val/MAE."""
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper",
                        reason="the Optuna sweeper is an extra: pip install -e '.[search]'")
    root = tiny_dataset("omnithings").parent
    cmd = [*_romni_train(), "-m", "--config-dir", "sweeps", "--config-name", "lr_search", "data=omnithings",
           *_tiny_overrides(root), "data.test_sets=[omnithings]", "trainer.max_time=null",
           "trainer.check_val_every_n_epoch=1", "hydra.sweeper.n_trials=3", "hydra.sweeper.sampler.n_startup_trials=2"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    runs = Path(os.environ["ROMNI_RUNS_DIR"])
    (result,) = runs.glob("lr_search/multirun/*/optimization_results.yaml")
    best = yaml.safe_load(result.read_text())
    jobs = sorted(result.parent.glob("*/csv/metrics.csv"))
    assert len(jobs) == 3
    trials: dict[float, float] = {}
    for metrics in jobs:
        rate = float(yaml.safe_load((metrics.parents[1] / "config.yaml").read_text())["module"]["lr"])
        assert 2e-4 <= rate <= 5e-3
        rows = [line.split(",") for line in metrics.read_text().splitlines()]
        column = rows[0].index("val/MAE")
        trials[rate] = [float(r[column]) for r in rows[1:] if len(r) > column and r[column]][-1]
    assert best["best_value"] == pytest.approx(min(trials.values()))
    assert best["best_params"]["module.lr"] == pytest.approx(min(trials, key=trials.__getitem__))


def test_latest_finds_the_parent_of_the_same_seed(tmp_path: Path) -> None:
    from romnistereo.training.lineage import RunFolderError, resolve_init_source

    def finished(name: str, seed: int) -> Path:
        run = tmp_path / "main_table_pretrain_C4" / "multirun" / name
        (run / "checkpoints").mkdir(parents=True)
        (run / "checkpoints" / "last.ckpt").write_bytes(b"")
        (run / "config.yaml").write_text(yaml.safe_dump({"seed": seed}))
        (run / "metrics.json").write_text("{}")
        return run

    seed0 = finished("0", 0)
    seed1 = finished("1", 1)
    newer = (seed0 / "metrics.json").stat().st_mtime + 10
    os.utime(seed1 / "metrics.json", (newer, newer))  # seed 1's is the newest run overall
    assert resolve_init_source("latest:main_table_pretrain_C4", tmp_path) == seed1
    assert resolve_init_source("latest:main_table_pretrain_C4:seed=0", tmp_path) == seed0
    with pytest.raises(RunFolderError, match="no finished 'main_table_pretrain_C4' run with seed=2"):
        resolve_init_source("latest:main_table_pretrain_C4:seed=2", tmp_path)
    with pytest.raises(RunFolderError, match="expected latest:<task> or latest:<task>:seed=<whole number>"):
        resolve_init_source("latest:main_table_pretrain_C4:lr=1", tmp_path)
