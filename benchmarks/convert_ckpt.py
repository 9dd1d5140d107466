"""Convert a romni-train Lightning checkpoint (``last.ckpt``) into an official-format ``.pth`` for romni-bench.

    python benchmarks/convert_ckpt.py RUN_DIR/checkpoints/last.ckpt OUT.pth
"""

from __future__ import annotations

import sys

import torch

from romnistereo.model import save_official_checkpoint
from romnistereo.training.network import build_network


def main() -> None:
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    ckpt = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
    net_cfg = ckpt["hyper_parameters"]["net"]
    model, _ = build_network(net_cfg)
    model.load_state_dict({k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")})
    save_official_checkpoint(model, sys.argv[2])
    print(f"wrote {sys.argv[2]} (base_channel {model.base_channel}, num_invdepth {model.num_invdepth})")


if __name__ == "__main__":
    main()
