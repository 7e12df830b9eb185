"""The statistics of the report: box-plot figures, the paired Wilcoxon signed-rank test, the sim-to-sim gap, the
Student-t interval of a mean over training seeds."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

LOWER_IS_BETTER = {  # per figure: whether a lower value is the better one
    "cle_px_median": True,
    "pointing_error_deg_median": True,
    "lost_frames_percent": True,
    "ro_percent": True,
    "recognition_p_mean": False,
}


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
    median and mean of the differences (KURL − other), the signed-rank sums of the positive and the negative
    differences (zero differences left out, as the test leaves them out), and whether KURL is the better one: by
    which rank sum is larger, the side the test's evidence is on (None when they are equal). The mean difference
    can point the other way: one large loss outweighs many small gains in the mean, not in the ranks; the report
    shows both."""
    from scipy.stats import rankdata, wilcoxon

    pairs = [
        (k, o) for k, o in zip(kurl, other) if k is not None and o is not None and math.isfinite(k) and math.isfinite(o)
    ]
    if not pairs:
        return {"p_value": None, "n": 0, "median_diff": None, "mean_diff": None, "rank_sum_positive": None,
                "rank_sum_negative": None, "kurl_better": None}  # fmt: skip
    d = np.array([k - o for k, o in pairs])
    p = 1.0 if np.all(d == 0) else float(wilcoxon(d).pvalue)
    nonzero = d[d != 0]
    ranks = rankdata(np.abs(nonzero))  # ties share their mean rank, as in the test's statistic
    positive, negative = float(ranks[nonzero > 0].sum()), float(ranks[nonzero < 0].sum())
    better = None if positive == negative else (negative > positive) == lower_is_better
    return {"p_value": p, "n": len(pairs), "median_diff": float(np.median(d)), "mean_diff": float(d.mean()),
            "rank_sum_positive": positive, "rank_sum_negative": negative, "kurl_better": better}  # fmt: skip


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


def t_interval(values: list[float | None], level: float = 0.95) -> dict[str, Any]:
    """The mean of the finite `values` and its two-sided `level` interval from Student's t with n − 1 degrees of
    freedom (mean ± t · s / √n, s the sample standard deviation); the interval is None for fewer than two values."""
    from scipy.stats import t

    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"mean": None, "ci": None, "n": 0}
    if v.size == 1:
        return {"mean": float(v[0]), "ci": None, "n": 1}
    half = float(t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    mean = float(v.mean())
    return {"mean": mean, "ci": [mean - half, mean + half], "n": int(v.size)}
