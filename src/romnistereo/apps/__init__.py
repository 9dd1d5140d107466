"""The command-line applications: romni-train, romni-eval, romni-predict, romni-bench.

Importing this package (each application does, before torch) sets ``OMP_WAIT_POLICY=PASSIVE`` unless the
environment already chooses a policy. Why: on CPU the model's Winograd convs run on NNPACK's own thread pool and
everything else on OpenMP's; with OpenMP's default waiting its idle workers spin for milliseconds after every
parallel region and take the cores NNPACK's threads need. At the paper size on 2 cores that made a training step
1.33x instead of 1.77x the official code's speed, inference 1.80x instead of 2.22x (BENCHMARKS.md), while the
official code's own times stayed within noise. The variable only acts if set before torch loads OpenMP, so a
script that imports torch first keeps its own setting (set the variable there, see the README).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
