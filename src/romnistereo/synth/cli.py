"""``romni-synth``: render a synthetic dataset folder in the OmniMVS layout (argument parsing only).

Example::

    romni-synth --preset omnithings --out data/synth_things --frames 64 --seed 0

Exit codes: 0 done; 2 refused (the output folder holds foreign files, or an earlier dataset without
``--overwrite``) or bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys

from romnistereo.geometry.rig import ConfigError
from romnistereo.synth.generate import DEFAULT_SCALE, URBAN, OutputDirError, default_gt_width, generate_dataset
from romnistereo.synth.scenes import PRESETS


def available_cpus() -> int:
    """CPU cores this process may run on (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def build_parser() -> argparse.ArgumentParser:
    presets = "; ".join(f"{p.name}: {p.description} (min depth {p.min_depth} m)" for p in PRESETS.values())
    parser = argparse.ArgumentParser(
        prog="romni-synth",
        description="Render a synthetic 4-fisheye dataset (images, masks, full-sphere inverse-depth GT, config.yaml) "
                    "readable by the OmniMVS / RomniStereo loaders.",
        epilog=f"Presets: {presets}.",
    )
    parser.add_argument("--preset", required=True, choices=list(PRESETS), help="scene family and lighting")
    parser.add_argument("--out", required=True, help="output folder (absent, empty, or an earlier romni-synth output)")
    parser.add_argument("--frames", required=True, type=int, help="number of frames N, numbered 1..N")
    parser.add_argument("--seed", type=int, default=0, help="non-negative seed (default 0)")
    parser.add_argument("--calib", default=URBAN,
                        help="'urban' (the embedded real urban rig, default) or a path to an OmniMVS config.yaml")
    parser.add_argument("--scale", type=float, default=DEFAULT_SCALE,
                        help=f"image scale of the calibration (default {DEFAULT_SCALE}: 768x800 -> 192x200)")
    parser.add_argument("--gt-width", type=int, default=None,
                        help="GT panorama width W (W/2 rows, full sphere); default 640*scale rounded to a multiple "
                             f"of 32, at least 256 (scale {DEFAULT_SCALE}: {default_gt_width(DEFAULT_SCALE)}, "
                             f"scale 1: {default_gt_width(1.0)})")
    parser.add_argument("--overwrite", action="store_true", help="replace the frames of an earlier romni-synth output")
    parser.add_argument("--workers", type=int, default=0,
                        help="rendering processes, each single-threaded (default 0: one per available CPU core; "
                             "1: render in this process)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (the console script passes it to ``sys.exit``)."""
    args = build_parser().parse_args(argv)
    workers = args.workers if args.workers > 0 else available_cpus()
    try:
        result = generate_dataset(
            preset=args.preset,
            out=args.out,
            frames=args.frames,
            seed=args.seed,
            calib=args.calib,
            scale=args.scale,
            gt_width=args.gt_width,
            overwrite=args.overwrite,
            workers=workers,
        )
    except OutputDirError as err:
        print(f"romni-synth: refused: {err}", file=sys.stderr)
        return 2
    except (ValueError, ConfigError) as err:
        print(f"romni-synth: error: {err}", file=sys.stderr)
        return 2
    print(f"romni-synth: wrote {result.frames} frames of '{args.preset}' to {result.path} in {result.seconds:.1f} s "
          f"({result.frames_per_second:.1f} frames/s)")
    return 0


if __name__ == "__main__":  # pragma: no cover - `python -m romnistereo.synth.cli`
    sys.exit(main())
