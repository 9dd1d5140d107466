"""Plain-text tables of OmniMVS metrics for the console (what romni-train and romni-eval print)."""

from __future__ import annotations

from collections.abc import Mapping

METRIC_ORDER = (">1", ">3", ">5", "MAE", "RMS")


def metrics_table(results: Mapping[str, Mapping[str, float]], title: str = "metrics") -> str:
    """``{dataset: {metric: value}}`` as an aligned table, one row per dataset (values in %)."""
    header = ["dataset", *METRIC_ORDER]
    rows = [[name, *(f"{vals.get(k, float('nan')):.2f}" for k in METRIC_ORDER)] for name, vals in results.items()]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    lines = [title, fmt(header), fmt(["-" * w for w in widths]), *(fmt(r) for r in rows)]
    return "\n".join(lines)
