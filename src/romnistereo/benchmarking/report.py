"""What a run writes: the machine's description (in every entry), the console table and the JSON file."""

from __future__ import annotations

import json
import math
import os
import platform
from typing import Any

from romnistereo.atomic import atomic_write

TABLE_COLUMNS = ("case", "backend", "ours_s", "ref_s", "ratio", "ours_peak_mb", "ref_peak_mb", "mem_ratio",
                 "max_abs_diff", "mean_abs_diff")


def native_bf16() -> bool:
    """Whether oneDNN has bf16 units here (AVX512-BF16 / AMX); without them it emulates bf16, very slowly."""
    from romnistereo.accel import native_bf16_cpu

    return native_bf16_cpu()


def _cpu_capability() -> str:
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # noqa: BLE001
        return "unknown"


def machine_info() -> dict[str, Any]:
    import torch

    from romnistereo.training.module import cpu_model_name

    info: dict[str, Any] = {
        "cpu": cpu_model_name(), "cores": os.cpu_count(), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "mkldnn_bf16": native_bf16(), "capability": _cpu_capability(),
    }
    try:
        info["loadavg"] = os.getloadavg()
    except OSError:
        pass
    return info


def _fmt(v: Any, spec: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def print_table(entries: list[dict[str, Any]]) -> None:
    """One row per entry (errors as ERR, with their reason below), then each entry's stage times."""
    rows = [[_fmt(e.get(c)) if "error" not in e or c in ("case", "backend") else "ERR" for c in TABLE_COLUMNS]
            for e in entries]
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(TABLE_COLUMNS)]
    print("  ".join(c.ljust(w) for c, w in zip(TABLE_COLUMNS, widths)))
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)))
    for e in entries:
        name = e["case"] + (f" ({e['backend']})" if e.get("backend") else "")
        if "error" in e:
            print(f"{name}: {e['error']} {' | '.join(e.get('stderr_tail', [])[-3:])}")
        if "skipped" in e:
            print(f"{name}: skipped: {e['skipped']}")
        for impl, st in e.get("stages", {}).items():
            parts = ", ".join(f"{k} {v:.3f}" for k, v in sorted(st["seconds"].items()))
            print(f"  {name} {impl} stages (s): {parts}")


def _finite(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def write_json(path: str, report: dict[str, Any]) -> None:
    """Write ``report`` (non-finite numbers as null), replacing ``path`` only once the whole file is written."""
    with atomic_write(path) as tmp, open(tmp, "w") as f:
        json.dump(_finite(report), f, indent=1)
