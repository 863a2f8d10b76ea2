"""Summary statistics shared by the bench scripts (bench_dask.py, bench_video.py)."""
from __future__ import annotations

import numpy as np


def quantiles(v) -> dict:
    """Median, quartiles, IQR (75th - 25th percentile), min and max of ``v``."""
    a = np.asarray(v, float)
    q25, q50, q75 = np.percentile(a, [25, 50, 75])
    return {"median": float(q50), "q25": float(q25), "q75": float(q75), "iqr": float(q75 - q25),
            "min": float(a.min()), "max": float(a.max())}
