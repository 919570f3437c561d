"""Coarse clock search: masked normalised cross-correlation on a uniform grid, and its peak.

Arrays only; lags in samples of the grid.
"""

from __future__ import annotations

import numpy as np
from scipy import signal


def masked_xcorr(f: np.ndarray, mf: np.ndarray, g: np.ndarray, mg: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pearson correlation of f[i + k] with g[i] over the samples both masks keep, for every lag k.

    f (Nf x C), g (Ng x C) on the same uniform step; returns (lags, r (K x C), n (K)) for
    k = -(Ng-1) .. Nf-1, where n is the number of overlapping valid samples.
    """
    f = np.asarray(f, float).reshape(len(mf), -1)
    g = np.asarray(g, float).reshape(len(mg), -1)
    mf_ = mf.astype(float)
    mg_ = mg.astype(float)

    def corr(a, b):
        return signal.correlate(a, b, mode="full", method="fft")

    n = np.rint(corr(mf_, mg_))
    lags = np.arange(-(len(mg) - 1), len(mf))
    r = np.zeros((lags.size, f.shape[1]))
    safe = np.maximum(n, 1.0)
    for c in range(f.shape[1]):
        fc = np.where(mf, f[:, c] - f[mf, c].mean(), 0.0) if mf.any() else np.zeros(len(mf))
        gc = np.where(mg, g[:, c] - g[mg, c].mean(), 0.0) if mg.any() else np.zeros(len(mg))
        sf, sg = corr(fc, mg_), corr(mf_, gc)
        sff, sgg = corr(fc * fc, mg_), corr(mf_, gc * gc)
        sfg = corr(fc, gc)
        num = sfg - sf * sg / safe
        vf = sff - sf * sf / safe
        vg = sgg - sg * sg / safe
        eps_f = 1e-12 * float(np.max(vf, initial=0.0))
        eps_g = 1e-12 * float(np.max(vg, initial=0.0))
        good = (n >= 3) & (vf > eps_f) & (vg > eps_g) & (vf > 0) & (vg > 0)
        r[good, c] = num[good] / np.sqrt(vf[good] * vg[good])
    return lags, np.clip(r, -1.0, 1.0), n


def peaks_score(r: np.ndarray, weights: np.ndarray, signed: bool) -> np.ndarray:
    """Per-lag score over the channels of ``r`` (K x C), weighted: the signed mean or the RMS."""
    w = weights / weights.sum()
    if signed:
        return r @ w
    return np.sqrt(np.clip((r * r) @ w, 0.0, None))


def parabolic_peak(s: np.ndarray, k: int) -> float:
    """Where between samples (-0.5..0.5) the peak at index ``k`` of ``s`` is, by the parabola
    through k-1, k, k+1 (0 at an edge, next to a non-finite value, or without a maximum)."""
    if 0 < k < s.size - 1 and np.isfinite(s[k - 1]) and np.isfinite(s[k + 1]):
        den = s[k - 1] - 2 * s[k] + s[k + 1]
        if den < 0:
            return float(np.clip(0.5 * (s[k - 1] - s[k + 1]) / den, -0.5, 0.5))
    return 0.0


def second_peak(score: np.ndarray, ok: np.ndarray, k: int) -> float:
    """The best score outside the main lobe around index k (the lobe ends at the first minimum)."""
    s = np.where(ok, score, -np.inf)
    lo = k
    while lo > 0 and s[lo - 1] <= s[lo] and np.isfinite(s[lo - 1]):
        lo -= 1
    hi = k
    while hi < s.size - 1 and s[hi + 1] <= s[hi] and np.isfinite(s[hi + 1]):
        hi += 1
    outside = np.concatenate([s[:lo], s[hi + 1:]])
    outside = outside[np.isfinite(outside)]
    return float(max(outside.max(initial=0.0), 0.0))
