"""The benchmark harness behind ``romni-bench`` (:mod:`romnistereo.apps.bench` is its command line).

* :mod:`~romnistereo.benchmarking.cases`: the sizes, the case names and the fixtures every worker builds the same
  way (rig, sweep grids, input images, the weights both networks load);
* :mod:`~romnistereo.benchmarking.official`: the official RomniStereo code, imported at run time from a checkout;
* :mod:`~romnistereo.benchmarking.instrument`: stage times from ``torch.profiler`` ranges, each stage's FLOPs and
  bytes, this machine's conv rate and copy bandwidth;
* :mod:`~romnistereo.benchmarking.worker`: one measurement per fresh subprocess, and how to start one;
* :mod:`~romnistereo.benchmarking.suite`: one JSON entry per case and backend, from the workers' results;
* :mod:`~romnistereo.benchmarking.report`: the machine's description, the console table, the JSON file.

Nothing here imports torch at import time: the command line sets OpenMP's wait policy before torch loads.
"""
