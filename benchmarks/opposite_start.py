"""All-weighting whose two softmaxes start at the opposite camera pairs, for measuring what its initial mix costs.

An experiment, not a switch of the package: the reference softmax starts on front + back and the target's on
right + left (output biases +-``bias``), instead of both near the same uniform mix of the four cameras. The same
parameters as ``romnistereo.model.AllWeighting``, so its checkpoints load into the package's all-weighting.
sweeps/README.md, "What the synthetic ablation found", has what it measured.

    PYTHONPATH=benchmarks romni-train --config-dir sweeps --config-name ablation profile=synthetic \\
        variant=all_weighting seed=3 model.volume_generator._target_=opposite_start.OppositeStartAllWeighting
"""

from __future__ import annotations

import torch

from romnistereo.model import AllWeighting


class OppositeStartAllWeighting(AllWeighting):
    """``AllWeighting`` with the output biases of its two mappings (4 logits, cameras front, right, back, left) set
    to (+b, -b, +b, -b) for the reference and (-b, +b, -b, +b) for the target: at b = 2 each softmax starts with
    ~0.49 on each camera of its pair (the full model's opposite pairs) instead of ~0.25 on every camera."""

    def __init__(self, channels: int, grid_embedding: bool = False, bias: float = 2.0) -> None:
        super().__init__(channels, grid_embedding)
        with torch.no_grad():
            self.reference_mapping.linear2.bias.copy_(torch.tensor([bias, -bias, bias, -bias]))
            self.target_mapping.linear2.bias.copy_(torch.tensor([-bias, bias, -bias, bias]))
