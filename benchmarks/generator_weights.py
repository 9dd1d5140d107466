"""How a run's volume generator weighs the four cameras: per test set, on a few test frames of a ``romni-train`` run's
checkpoint, the weight it puts on cameras that do not see a sphere point, how peaked its weights are, and how much
the reference and the target volume are the same mix of cameras (where they are, their correlation is the
volume's correlation with itself).

The paper's Fig. 3 shows the same weights as masks. Every generator is expressed as four per-camera weights of the
reference and of the target volume, [B, 4, h, w, n] each (cameras front, right, back, left): opposite interleaving
as its binary column masks, opposite adaptive weighting as (W_f, 0, 1 - W_f, 0) and (0, W_r, 0, 1 - W_r),
all-weighting as its two softmaxes. BENCHMARKS.md, "Synthetic ablation budget", has what this measured.

    python benchmarks/generator_weights.py RUN_DIR [--checkpoint last] [--frames 3] [--cache-dir DIR]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch import Tensor

from romnistereo.apps.runs import load_run
from romnistereo.model.generators import AllWeighting, Interleaving, OppositeAdaptive, VolumeGenerator
from romnistereo.model.sweep import spherical_sweep

CAMERAS = ("front", "right", "back", "left")


def camera_weights(generator: VolumeGenerator, volumes: list[Tensor], grids: Tensor) -> tuple[Tensor, Tensor]:
    """The generator's weights of the four volumes in the reference and in the target, each [B, 4, h, w, n]
    (summing to 1 over dim 1), for ``volumes`` (four [B, C, h, w, n]) and ``grids`` [4, h, w, n, 2]."""
    b, _, h, w, n = volumes[0].shape
    if isinstance(generator, AllWeighting):
        return generator.weights(volumes, grids)
    if isinstance(generator, OppositeAdaptive):
        w_f, w_r = generator.weights(volumes, grids)
        zero = torch.zeros_like(w_f)
        return torch.cat([w_f, zero, 1 - w_f, zero], 1), torch.cat([zero, w_r, zero, 1 - w_r], 1)
    if isinstance(generator, Interleaving):
        front, right = (m.to(volumes[0].dtype).view(1, 1, 1, w, 1).expand(b, 1, h, w, n)
                        for m in generator.masks(w, volumes[0].device))
        zero = torch.zeros_like(front)
        return torch.cat([front, zero, 1 - front, zero], 1), torch.cat([zero, right, zero, 1 - right], 1)
    raise TypeError(f"no camera weights for a {type(generator).__name__}")


def weight_statistics(w_ref: Tensor, w_tgt: Tensor, visible: Tensor) -> dict[str, object]:
    """Statistics of the weights ``w_ref``, ``w_tgt`` [B, 4, h, w, n] given which camera sees each sphere point,
    ``visible`` [4, h, w, n] bool, averaged over every sphere point and frame:

    - ``weight_on_unseen_ref`` / ``_tgt``: the total weight on the cameras that do not see the point (0..1);
    - ``max_weight_ref`` / ``_tgt``: the largest of the four weights (0.25 for a uniform mix, 1 for one camera);
    - ``shared_weight``: sum over cameras of min(reference weight, target weight): how much of the two volumes is
      the same mix of cameras (0: disjoint cameras, as in every opposite combination; 1: the same mix);
    - ``same_camera``: the fraction of points whose reference and target take their largest weight from the same
      camera;
    - ``argmax_share_ref`` / ``_tgt``: per camera, the fraction of points where it has the largest weight.
    """
    unseen = (~visible).to(w_ref.dtype)[None]
    top_ref, top_tgt = w_ref.argmax(1), w_tgt.argmax(1)
    return {
        "weight_on_unseen_ref": float((w_ref * unseen).sum(1).mean()),
        "weight_on_unseen_tgt": float((w_tgt * unseen).sum(1).mean()),
        "max_weight_ref": float(w_ref.amax(1).mean()),
        "max_weight_tgt": float(w_tgt.amax(1).mean()),
        "shared_weight": float(torch.minimum(w_ref, w_tgt).sum(1).mean()),
        "same_camera": float((top_ref == top_tgt).float().mean()),
        "argmax_share_ref": {cam: float((top_ref == i).float().mean()) for i, cam in enumerate(CAMERAS)},
        "argmax_share_tgt": {cam: float((top_tgt == i).float().mean()) for i, cam in enumerate(CAMERAS)},
    }


def measure(run_dir: Path, checkpoint: str, frames: int, cache_dir: str | None) -> dict[str, dict[str, object]]:
    """:func:`weight_statistics` per test set of the run, over its first ``frames`` test frames (each frame's
    statistics averaged)."""
    module, datamodule = load_run(run_dir, checkpoint, cache_dir, "test")
    module.eval()
    net = module.net
    results: dict[str, dict[str, object]] = {}
    for name, loader in zip(datamodule.test_sets, datamodule.test_dataloader()):
        grid = module.grids_for(name)
        visible = (grid > -1.5).all(-1)  # the sweep marks points outside a camera's FoV with -2
        per_frame: list[dict[str, object]] = []
        with torch.no_grad():
            for index, batch in enumerate(loader):
                if index >= frames:
                    break
                images = batch["images"]
                features = net.encoder(images.flatten(0, 1)).float()
                features = features.view(images.shape[0], len(CAMERAS), *features.shape[1:])
                volumes = spherical_sweep(features, grid)
                per_frame.append(weight_statistics(*camera_weights(net.volume_gen, volumes, grid), visible))
        results[name] = _mean(per_frame)
    return results


def _mean(items: list[dict[str, object]]) -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in items[0].items():
        if isinstance(value, dict):
            out[key] = _mean([item[key] for item in items])  # type: ignore[misc]
        else:
            out[key] = sum(float(item[key]) for item in items) / len(items)  # type: ignore[arg-type]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--checkpoint", default="last", help="checkpoint file name without .ckpt (default: last)")
    parser.add_argument("--frames", type=int, default=3, help="test frames per test set (default 3)")
    parser.add_argument("--cache-dir", default=None, help="paths.cache_dir, where the run's synthetic data is")
    args = parser.parse_args()
    print(json.dumps(measure(args.run_dir, args.checkpoint, args.frames, args.cache_dir), indent=2))


if __name__ == "__main__":
    main()
