"""romni-report compares like with like: custom models get rows of their own, runs of different recipes are
reported as separate groups, and run folders whose config cannot be read are listed."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from romnistereo.report.cli import build_report, main
from romnistereo.report.collect import collect
from romnistereo.report.groups import group_runs, world_size
from romnistereo.report.tables import build_tables

from test_report import make_ablation, make_main, make_run, metrics_for

CUSTOM_GENERATOR = {"_target_": "mypkg.gens.MyGenerator", "_partial_": True, "grid_embedding": True}


def edit_config(run: Path, change: Any) -> None:
    """Apply ``change(config)`` to a fabricated run's config.yaml."""
    config = yaml.safe_load((run / "config.yaml").read_text())
    change(config)
    (run / "config.yaml").write_text(yaml.safe_dump(config))


def make_synthetic(config: dict[str, Any]) -> None:
    config["data"]["_target_"] = "romnistereo.data.datamodule.SyntheticDataModule"
    config["profile"] = {"name": "synthetic"}
    config["trainer"]["max_steps"] = 1600


def rows(table: Any) -> dict[str, Any]:
    return {row.key: row for row in table.rows}


def test_custom_generator_gets_its_own_row_not_the_full_models(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    make_run(root, "a/0", "full", metrics=metrics_for(10.0), seed=0)
    make_run(root, "a/1", "full", metrics=metrics_for(20.0), seed=1)
    # Saved before the record was read off the model: `variant: full` with a generator of no variant.
    old = make_run(root, "a/2", "full", metrics=metrics_for(1000.0), seed=2)
    edit_config(old, lambda c: c["model"].update(volume_generator=CUSTOM_GENERATOR))
    # As romni-train records it: custom with the parts named; another context, so another row.
    new = make_run(root, "a/3", "full", metrics=metrics_for(3000.0), seed=0)

    def record_custom(config: dict[str, Any]) -> None:
        config["model"].update(volume_generator=CUSTOM_GENERATOR,
                               context={"_target_": "romnistereo.model.ZeroContext", "_partial_": True})
        config["variant"] = "custom"
        config["variant_detail"] = {"volume_generator": "mypkg.gens.MyGenerator(grid_embedding=True)",
                                    "context": "romnistereo.model.ZeroContext"}

    edit_config(new, record_custom)
    report = build_report([root], tmp_path / "out")
    ablation = rows({t.name: t for t in report.tables}["ablation"])
    full = ablation["full"]
    assert full.n == 2 and full.cells[("omnithings", ">1")].ours == 15.0  # (10 + 20) / 2, the custom runs left out
    old_row = "custom (volume_generator=mypkg.gens.MyGenerator(grid_embedding=True), " \
              "context=romnistereo.model.AdaptiveContext)"
    new_row = "custom (volume_generator=mypkg.gens.MyGenerator(grid_embedding=True), " \
              "context=romnistereo.model.ZeroContext)"
    assert [r.path.name for r in ablation[old_row].runs] == ["2"]
    assert ablation[old_row].cells[("omnithings", ">1")].ours == 1000.0
    assert [r.path.name for r in ablation[new_row].runs] == ["3"]
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    assert doc["ablation"]["full"]["omnithings"][">1"] == {"mean": 15.0, "std": pytest.approx(50 ** 0.5), "n": 2}
    assert set(doc["differences"]) == {"interleaving", "all_weighting", "no_grid_embedding", "zero_context"}
    assert {r["path"].rsplit("/", 1)[1]: r["variant"] for r in doc["runs"]} == {
        "0": "full", "1": "full", "2": old_row, "3": new_row}
    md = (tmp_path / "out" / "ablation.md").read_text()
    assert f"**{new_row}** (ours)" in md
    warnings = "\n".join(w for t in report.tables for w in t.warnings)
    assert "a/2: variant key says 'full' but the model settings are those of 'custom (" in warnings


def test_mixed_recipes_make_groups_and_never_compare_across_them(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "runs"
    make_run(root, "a/0", "full", metrics=metrics_for(10.0), seed=0)
    make_run(root, "a/1", "full", metrics=metrics_for(12.0), seed=1)
    make_run(root, "a/2", "full", metrics=metrics_for(14.0), seed=2)
    # The interleaving runs are synthetic: far better numbers than the real full model, but another recipe.
    for seed in (0, 1):
        run = make_run(root, f"a/{3 + seed}", "interleaving", metrics=metrics_for(1.0 + seed), seed=seed)
        edit_config(run, make_synthetic)
    assert main([str(root), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "  recipe group 1 (3 runs): data._target_=<absent>, profile.name=<absent>, " \
           "ablation:pretrain trainer.max_steps=<absent>" in printed
    assert "  recipe group 2 (2 runs): data._target_=romnistereo.data.datamodule.SyntheticDataModule, " \
           "profile.name=synthetic, ablation:pretrain trainer.max_steps=1600" in printed
    assert "warning: the runs follow 2 different recipes" in printed

    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    # Top level: the largest group, the real full model alone: no interleaving mean, no difference, no tau pair.
    assert doc["ablation"]["full"]["omnithings"][">1"]["n"] == 3 and doc["ablation"]["interleaving"] == {}
    assert doc["differences"]["interleaving"] == {}
    assert any(w.startswith("the runs follow 2 different recipes") for w in doc["warnings"])
    assert [len(g["runs"]) for g in doc["groups"]] == [3, 2]
    synthetic = doc["groups"][1]
    assert synthetic["recipe"]["data._target_"] == "romnistereo.data.datamodule.SyntheticDataModule"
    assert synthetic["stages"]["ablation:pretrain"]["trainer.max_steps"] == 1600
    assert synthetic["ablation"]["interleaving"]["omnithings"][">1"]["n"] == 2
    assert synthetic["ablation"]["full"] == {} and synthetic["differences"]["interleaving"] == {}
    assert all(t["tau"] is None for per in synthetic["tau"].values() for t in per.values())
    assert {r["path"].rsplit("/", 1)[1]: r["recipe_group"] for r in doc["runs"]} == {
        "0": 1, "1": 1, "2": 1, "3": 2, "4": 2}
    page = (tmp_path / "out" / "index.html").read_text()
    assert 'data-groups="2"' in page and '<section data-group="2">' in page
    assert "Recipe group 2 of 2 (2 runs): data._target_=romnistereo.data.datamodule.SyntheticDataModule" in page
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Recipe group 1 of 2 (3 runs)" in md and "## Recipe group 2 of 2 (2 runs)" in md
    assert "- the runs follow 2 different recipes" in md


def test_one_recipe_is_one_group_across_stages_and_tables(tmp_path: Path) -> None:
    make_ablation(tmp_path / "runs")
    make_main(tmp_path / "runs")
    runs = collect([tmp_path / "runs"])
    (group,) = group_runs(runs)
    assert len(group.runs) == len(runs) == 12
    assert set(group.stages) == {"ablation:pretrain", "main:pretrain", "main:finetune"}
    assert group.stages["main:pretrain"]["trainer.max_epochs"] == 30
    assert group.stages["main:finetune"]["trainer.max_epochs"] == 15


@pytest.mark.parametrize("trainer, expected", [
    ({}, 1), ({"devices": 4, "num_nodes": 2}, 8), ({"devices": [0, 1]}, 2), ({"devices": "3"}, 3),
    ({"devices": "auto"}, "devices=auto x num_nodes=1"),
])
def test_world_size(trainer: dict[str, Any], expected: Any) -> None:
    assert world_size({"trainer": trainer}) == expected


def test_world_size_and_lr_split_groups(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    make_run(root, "a/0", "full", metrics=metrics_for(1.0))
    ddp = make_run(root, "a/1", "full", metrics=metrics_for(1.0), seed=1)
    edit_config(ddp, lambda c: c["trainer"].update(devices=8))
    make_run(root, "a/2", "full", metrics=metrics_for(1.0), seed=2, lr=1e-3)
    groups = group_runs(collect([root]))
    assert sorted(len(g.runs) for g in groups) == [1, 1, 1]
    labels = " | ".join(g.label for g in groups)
    assert "world_size=8" in labels and "ablation:pretrain module.lr=0.001" in labels
    # build_tables alone (no grouping) still pools them, with its config warnings.
    ablation, _ = build_tables(collect([root]))
    assert rows(ablation)["full"].n == 3


def test_unreadable_run_folders_are_listed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "runs"
    make_run(root, "a/0", "full", metrics=metrics_for(1.0))
    torn = make_run(root, "a/1", "full", metrics=metrics_for(2.0), seed=1)
    (torn / "config.yaml").write_text("task_name: x\nmodel: {base_channel: [4\n")
    headless = make_run(root, "a/2", "full", metrics=metrics_for(3.0), seed=2)
    (headless / "config.yaml").unlink()
    dataset = root / "data" / "omnithings"  # another file's config.yaml, no run evidence: passed over
    dataset.mkdir(parents=True)
    (dataset / "config.yaml").write_text(yaml.safe_dump({"cameras": []}))

    assert main([str(root), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "1 runs (1 finished)" in printed
    assert f"  unreadable: {torn.resolve()}: config.yaml does not parse as YAML" in printed
    assert f"  unreadable: {headless.resolve()}: no config.yaml" in printed
    doc = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [u["path"] for u in doc["unreadable"]] == [str(torn.resolve()), str(headless.resolve())]
    assert doc["unreadable"][0]["reason"].startswith("config.yaml does not parse as YAML")
    assert sum(w.startswith("unreadable run folder ") for w in doc["warnings"]) == 2
    assert doc["ablation"]["full"]["omnithings"][">1"]["n"] == 1
    page = (tmp_path / "out" / "index.html").read_text()
    assert f'data-unreadable="{torn.resolve()}"' in page and f'data-unreadable="{headless.resolve()}"' in page
    assert f"`{torn.resolve()}`: config.yaml does not parse" in (tmp_path / "out" / "report.md").read_text()


def test_a_cell_launched_twice_counts_once_the_newest_run(tmp_path: Path) -> None:
    import os

    older = make_run(tmp_path / "runs", "launch1/0", variant="full", seed=1, metrics=metrics_for(1.0))
    newer = make_run(tmp_path / "runs", "launch2/0", variant="full", seed=1, metrics=metrics_for(3.0))
    make_run(tmp_path / "runs", "launch1/1", variant="full", seed=2, metrics=metrics_for(5.0))
    os.utime(older / "metrics.json", (1_000, 1_000))
    report = build_report([tmp_path / "runs"], tmp_path / "report")
    (row,) = [r for r in report.tables[0].rows if r.key == "full"]
    assert sorted(str(r.path) for r in row.runs) == sorted(str(p.resolve()) for p in (newer, tmp_path / "runs" /
                                                                                      "launch1" / "1"))
    doc = json.loads((tmp_path / "report" / "report.json").read_text())
    assert doc["ablation"]["full"]["omnithings"]["MAE"]["n"] == 2
    assert doc["ablation"]["full"]["omnithings"]["MAE"]["mean"] == pytest.approx((3.0 + 5.0) / 2 + 3)
    assert any(f"{newer.resolve()} counts, {older.resolve()} does not" in w for w in doc["warnings"])
    assert {r["path"]: r["status"] for r in doc["runs"]}[str(older.resolve())] == "duplicate"


def test_a_resumed_run_is_not_a_config_difference(tmp_path: Path) -> None:
    resumed = make_run(tmp_path / "runs", "0", variant="full", seed=0, metrics=metrics_for(1.0))
    make_run(tmp_path / "runs", "1", variant="full", seed=1, metrics=metrics_for(2.0))
    config = yaml.safe_load((resumed / "config.yaml").read_text())
    config["resumes"] = [{"how": "resume", "step": 69, "changed": {"logger.csv.version": {"run": "", "now": "r"}}}]
    (resumed / "config.yaml").write_text(yaml.safe_dump(config))
    table = build_tables(collect([tmp_path / "runs"]))[0]
    assert not [w for w in table.warnings if "resumes" in w]
    assert [r.n for r in table.rows if r.key == "full"] == [2]
