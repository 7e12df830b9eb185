"""The statistics of the report: box-plot figures, the paired Wilcoxon signed-rank test, the sim-to-sim gap."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def box_stats(values: np.ndarray) -> dict[str, float] | None:
    """Box-plot statistics: median, quartiles, whiskers at the 5th and 95th percentiles (matplotlib's bxp keys)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    q = np.percentile(v, [5, 25, 50, 75, 95])
    return {
        "whislo": float(q[0]),
        "q1": float(q[1]),
        "med": float(q[2]),
        "q3": float(q[3]),
        "whishi": float(q[4]),
        "mean": float(v.mean()),
        "n": int(v.size),
    }


def paired_wilcoxon(kurl: list[float | None], other: list[float | None], lower_is_better: bool) -> dict[str, Any]:
    """Wilcoxon signed-rank test of KURL against another method, episodes paired by seed.

    Returns the two-sided p-value (1.0 when every pair is tied, None without pairs), the number of pairs, the
    median and mean of the differences (KURL − other) and whether KURL is the better one (by the mean difference,
    which also decides when the median is 0)."""
    from scipy.stats import wilcoxon

    pairs = [
        (k, o) for k, o in zip(kurl, other) if k is not None and o is not None and math.isfinite(k) and math.isfinite(o)
    ]
    if not pairs:
        return {"p_value": None, "n": 0, "median_diff": None, "mean_diff": None, "kurl_better": None}
    d = np.array([k - o for k, o in pairs])
    p = 1.0 if np.all(d == 0) else float(wilcoxon(d).pvalue)
    mean = float(d.mean())
    better = None if mean == 0 else (mean < 0) == lower_is_better
    return {"p_value": p, "n": len(pairs), "median_diff": float(np.median(d)), "mean_diff": mean, "kurl_better": better}


def sim_to_sim_gap(world_model: float | None, full_sim: float | None, floor: float = 0.0) -> dict[str, float | None]:
    """|world model − full simulator|, absolute and relative to max(|full simulator|, floor).

    The floor keeps near-zero percentages (Ro of 0.0 % against 0.1 %) from making a huge relative gap out of a
    few frames: Ro's gap is taken relative to at least 1 percentage point."""
    if world_model is None or full_sim is None:
        return {"world_model": world_model, "full_sim": full_sim, "abs": None, "rel": None}
    diff = abs(world_model - full_sim)
    scale = max(abs(full_sim), floor)
    return {
        "world_model": world_model,
        "full_sim": full_sim,
        "abs": diff,
        "rel": diff / scale if scale > 0 else (0.0 if diff == 0 else math.inf),
    }
