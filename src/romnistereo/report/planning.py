"""Planning more seeds: Holm's correction, the seeds per arm a difference needs, and a stopping rule for adding seeds
in rounds.

Pure numbers, no run folders: :mod:`romnistereo.report.stats` uses :func:`holm_adjust` and :func:`seeds_needed` for
each table's differences; a study that adds seeds in rounds uses :func:`planned_looks` and :func:`sequential_look`.
All tests are two-sided Welch t tests of ``mean(a) - mean(b)``.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from scipy import stats as st

#: The error rate of a verdict (two-sided), and the power a planned number of seeds aims at.
ALPHA, POWER = 0.05, 0.8
#: The most seeds per arm :func:`seeds_needed` searches; beyond it the answer is "more than MAX_SEEDS".
MAX_SEEDS = 1000

K = TypeVar("K", bound=Hashable)


# -- Holm -----------------------------------------------------------------------------------------------------------


def holm_adjust(p_values: Sequence[float | None]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input order.

    With the p-values sorted ascending, p_(1) <= ... <= p_(m): adjusted_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)).
    Rejecting every hypothesis with adjusted p <= alpha keeps the family-wise error rate <= alpha under any
    dependence. A None (no test possible: too few seeds, no spread) stays in the family as p = 1: it is a hypothesis
    of the family that cannot be rejected.
    """
    values = [1.0 if p is None or not math.isfinite(p) else float(p) for p in p_values]
    m = len(values)
    adjusted = [1.0] * m
    running = 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda j: values[j])):
        running = max(running, min(1.0, (m - rank) * values[i]))
        adjusted[i] = running
    return adjusted


def holm_reject(p_values: Sequence[float | None], alpha: float = ALPHA) -> list[bool]:
    """Which hypotheses Holm's procedure at family-wise level ``alpha`` rejects, in the input order."""
    return [p <= alpha for p in holm_adjust(p_values)]


# -- seeds needed ---------------------------------------------------------------------------------------------------


def welch_power(diff: float, sd_a: float, sd_b: float, n: int | np.ndarray, alpha: float = ALPHA
                ) -> float | np.ndarray:
    """The power of a two-sided Welch t test at level ``alpha`` with ``n`` seeds in each arm, for a true difference
    ``diff`` between arms with standard deviations ``sd_a``, ``sd_b`` (same unit as ``diff``).

    With equal n the Welch-Satterthwaite df is (n - 1) (sa^2 + sb^2)^2 / (sa^4 + sb^4); the statistic follows a
    noncentral t with that df and noncentrality |diff| / sqrt((sa^2 + sb^2) / n).
    """
    n_arr = np.asarray(n, dtype=float)
    va, vb = sd_a ** 2, sd_b ** 2
    df = (n_arr - 1.0) * (va + vb) ** 2 / (va ** 2 + vb ** 2)
    nc = abs(diff) / np.sqrt((va + vb) / n_arr)
    crit = st.t.ppf(1.0 - alpha / 2.0, df)
    power = st.nct.sf(crit, df, nc) + st.nct.cdf(-crit, df, nc)
    return float(power) if np.ndim(power) == 0 else power


@dataclass(frozen=True)
class SeedsNeeded:
    """Seeds per arm that an observed difference and spread imply for a two-sided test at ``alpha`` to resolve it
    with probability ``power``.

    ``per_arm``: that number (>= 2); None when it is unknown (``why`` says why) or above the search cap
    (``more_than`` holds the cap).
    """

    per_arm: int | None
    more_than: int | None = None
    why: str = ""
    alpha: float = ALPHA
    power: float = POWER

    @property
    def text(self) -> str:
        """``7``, ``more than 1000`` or ``unknown (no spread)``."""
        if self.per_arm is not None:
            return str(self.per_arm)
        if self.more_than is not None:
            return f"more than {self.more_than}"
        return f"unknown ({self.why})"

    def document(self) -> dict[str, object]:
        """The ``seeds_needed`` object of ``report.json``."""
        return {"per_arm": self.per_arm, "more_than": self.more_than, "why": self.why or None, "text": self.text,
                "alpha": self.alpha, "power": self.power}


NO_DIFFERENCE, NO_SPREAD = "no difference observed", "no spread"


def seeds_needed(diff: float, sd_a: float | None, sd_b: float | None, alpha: float = ALPHA, power: float = POWER,
                 max_seeds: int = MAX_SEEDS) -> SeedsNeeded:
    """The smallest number of seeds per arm (equal in both arms, at least 2) at which a two-sided Welch t test at
    level ``alpha`` detects a true difference ``diff`` with probability ``power``, when the arms' standard deviations
    are the observed ``sd_a`` and ``sd_b`` (:func:`welch_power`).

    An arm of a single seed has no spread estimate (None): the other arm's is used for both. Unknown when the
    difference is 0 or neither arm has any spread (both None or 0); "more than ``max_seeds``" when even that many
    seeds fall short. The number plans with the observed difference taken as the truth: a planning figure, not a
    promise.
    """
    if diff is None or not math.isfinite(diff) or diff == 0.0:
        return SeedsNeeded(None, why=NO_DIFFERENCE, alpha=alpha, power=power)
    spreads = [s for s in (sd_a, sd_b) if s is not None and math.isfinite(s)]
    if not spreads or max(spreads) == 0.0:
        return SeedsNeeded(None, why=NO_SPREAD, alpha=alpha, power=power)
    sa = sd_a if sd_a is not None and math.isfinite(sd_a) else spreads[0]
    sb = sd_b if sd_b is not None and math.isfinite(sd_b) else spreads[0]
    n = np.arange(2, max_seeds + 1)
    reached = np.nonzero(np.asarray(welch_power(diff, sa, sb, n, alpha)) >= power)[0]
    if reached.size == 0:
        return SeedsNeeded(None, more_than=max_seeds, alpha=alpha, power=power)
    return SeedsNeeded(int(n[reached[0]]), alpha=alpha, power=power)


# -- adding seeds in rounds -----------------------------------------------------------------------------------------


def planned_looks(seeds: int, max_seeds: int, round_size: int = 1) -> int:
    """R, the number of looks of a study that looks at ``seeds`` seeds per arm now and after every round of
    ``round_size`` more, up to ``max_seeds`` (the last round may be shorter): 1 + ceil((max_seeds - seeds) / round).

    Raises:
        ValueError: ``seeds`` < 1, ``round_size`` < 1, or ``max_seeds`` < ``seeds``.
    """
    if seeds < 1 or round_size < 1:
        raise ValueError(f"planned_looks needs seeds >= 1 and round_size >= 1, got seeds={seeds}, "
                         f"round_size={round_size}")
    if max_seeds < seeds:
        raise ValueError(f"--max-seeds {max_seeds} is below the {seeds} seeds already run; give at least {seeds}")
    return 1 + math.ceil((max_seeds - seeds) / round_size)


def sequential_look(p_values: Mapping[K, float | None], looks: int, alpha: float = ALPHA) -> set[K]:
    """The comparisons resolved at one look of a study with ``looks`` (R) planned looks.

    ``p_values``: the two-sided p-value of every comparison still open at this look (None: not testable yet), on
    all the seeds run so far. The rule: Bonferroni over looks, Holm inside a look. Each look spends alpha / R; at a
    look, Holm's procedure at level alpha / R runs over the open comparisons only; a comparison resolved at one look
    is closed for good (it is not tested again and its verdict stands); after R looks (or at ``--max-seeds``) the
    comparisons still open stay unresolved.

    Why the family-wise error rate over all looks and comparisons stays <= alpha: a true null comparison is closed
    only by a false resolution, so until the first false resolution every true null is open. A first false
    resolution at look k then needs min over the true nulls T of their p-values at look k <= (alpha / R) / |T|
    (Holm's threshold for the first of them to fall), which has probability <= alpha / R by the union bound; summed
    over the R looks, <= alpha. This needs each p-value to be valid at its look: every comparison still open gets
    the same, planned seeds (both arms, a shared reference arm included, grow by the round size while any
    comparison is open), so its sample size at a look is fixed in advance. Testing every look at alpha instead
    (``looks=1`` at each look) inflates the error rate with each look.
    """
    if looks < 1:
        raise ValueError(f"sequential_look needs looks >= 1 (planned_looks), got {looks}")
    keys = list(p_values)
    rejected = holm_reject([p_values[k] for k in keys], alpha / looks)
    return {k for k, r in zip(keys, rejected) if r}
