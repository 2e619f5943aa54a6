r"""Zero-lag temporal smoothing of per-frame weights and poses, with gap filling.

The Whittaker smoother: penalised least squares with a second-difference penalty, solved as a
banded system in ``O(T)``; frames without a face take no part in the fit and are filled from
their neighbours (or held) by :func:`_fill`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["whittaker_smooth", "smoothing_margin", "jitter", "OneEuroFilter", "one_euro_filter"]


def whittaker_smooth(y: np.ndarray, smooth: float, valid: np.ndarray | None = None) -> np.ndarray:
    r"""Zero-lag smoothing of a sequence: the Whittaker smoother with a 2nd-difference penalty.

    ``z = argmin sum_t v_t ||z_t - y_t||^2 + smooth^4 sum_t ||z_{t+1} - 2 z_t + z_{t-1}||^2``,
    i.e. ``(V + smooth^4 D^T D) z = V y`` (pentadiagonal, solved banded in ``O(T)``). Frames
    with ``v_t = 0`` are filled in smoothly from their neighbours (linear extrapolation past
    the last valid frame: callers hold values there instead).

    Args:
        y: ``(T, C)`` (or ``(T,)``) sequence; rows with ``valid`` false may hold anything
            finite.
        smooth: time scale in frames (``>= 0``); the response halves at a period of about
            ``2 pi smooth`` frames. 0 returns ``y`` unchanged.
        valid: ``(T,)`` bool, frames to fit (default all).

    Returns:
        ``(T, C)`` smoothed sequence, float64.

    Raises:
        ValueError: ``smooth < 0`` or mismatched lengths.
    """
    from scipy.linalg import solveh_banded

    y = np.asarray(y, dtype=np.float64)
    squeeze = y.ndim == 1
    Y = y[:, None] if squeeze else y
    T = Y.shape[0]
    if smooth < 0:
        raise ValueError(f"smooth must be >= 0, got {smooth}")
    v = np.ones(T) if valid is None else np.asarray(valid, dtype=np.float64).reshape(-1)
    if v.shape[0] != T:
        raise ValueError(f"valid has {v.shape[0]} frames, y has {T}")
    if smooth == 0 or T < 3:
        return Y.copy() if not squeeze else Y[:, 0].copy()
    lam = float(smooth) ** 4
    diag = np.zeros(T)
    off1 = np.zeros(T - 1)
    off2 = np.zeros(T - 2)
    i = np.arange(T - 2)
    np.add.at(diag, i, 1.0)
    np.add.at(diag, i + 1, 4.0)
    np.add.at(diag, i + 2, 1.0)
    np.add.at(off1, i, -2.0)
    np.add.at(off1, i + 1, -2.0)
    off2 += 1.0
    ab = np.zeros((3, T))
    ab[2] = v + lam * diag + 1e-10
    ab[1, 1:] = lam * off1
    ab[0, 2:] = lam * off2
    Z = solveh_banded(ab, v[:, None] * np.nan_to_num(Y), lower=False, check_finite=False)
    return Z[:, 0] if squeeze else Z


def smoothing_margin(smooth: float) -> int:
    """Look-ahead (and look-behind) in frames after which the smoother's influence is < 1e-4.

    The impulse response of :func:`whittaker_smooth` decays like ``exp(-n / (sqrt(2) smooth))``.
    """
    return int(math.ceil(13.0 * max(float(smooth), 0.0))) + 8


def _fill(y: np.ndarray, valid: np.ndarray, smooth: float, hold_before, hold_value):
    """Smooth the valid rows of ``y (T, C)`` and fill the others (see the module docstring)."""
    T = y.shape[0]
    out = np.empty_like(y, dtype=np.float64)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        out[:] = hold_value[None]
        return out
    if smooth > 0:
        out[:] = whittaker_smooth(y, smooth, valid)
    else:
        t = np.arange(T)
        for c in range(y.shape[1]):
            out[:, c] = np.interp(t, idx, y[idx, c])
    # hold, never extrapolate: after the last face frame and before the first one
    out[idx[-1] + 1:] = out[idx[-1]]
    out[: idx[0]] = hold_before[None]
    return out


def jitter(weights, face_found=None) -> float:
    """Mean absolute second difference of ``weights (T, N)`` over runs of face frames."""
    W = np.asarray(weights.detach().cpu() if hasattr(weights, "detach") else weights,
                   dtype=np.float64)
    if W.shape[0] < 3:
        return 0.0
    d2 = W[2:] - 2 * W[1:-1] + W[:-2]
    if face_found is not None:
        f = np.asarray(face_found.cpu() if hasattr(face_found, "cpu") else face_found, bool)
        ok = f[2:] & f[1:-1] & f[:-2]
        if not ok.any():
            return 0.0
        d2 = d2[ok]
    return float(np.abs(d2).mean())


class OneEuroFilter:
    r"""Causal smoothing for live input: the One-Euro filter (Casiez, Roussel & Vogel, CHI 2012).

    Per channel, a sample ``x_t`` after ``dt`` seconds, ``a(fc) = 1 / (1 + 1 / (2 pi fc dt))``::

        dx_t = a(d_cutoff) (x_t - z_{t-1}) / dt + (1 - a(d_cutoff)) dx_{t-1}
        z_t  = a(fc_t) x_t + (1 - a(fc_t)) z_{t-1},    fc_t = min_cutoff + beta |dx_t|

    a low-pass whose cut-off rises with speed (steady values smoothed hard, fast moves pass with
    little lag); output ``t`` depends on samples ``<= t`` only.

    Args:
        latency: lag budget in seconds at rest, the low-pass time constant (sets ``min_cutoff =
            1 / (2 pi latency)``; default 1/30 s); ignored when ``min_cutoff`` is given.
        min_cutoff: cut-off frequency at rest, Hz.
        beta: how fast the cut-off rises with speed (per unit of ``|dx/dt|``).
        d_cutoff: cut-off of the speed estimate, Hz.

    Raises:
        ValueError: ``latency``, ``min_cutoff`` or ``d_cutoff`` not positive, or ``beta < 0``.

    Example:
        >>> f = OneEuroFilter(latency=0.05)
        >>> [round(float(f(np.array([v]), t / 30)[0]), 3) for t, v in enumerate([0, 1, 1, 1])]
        [0.0, 0.548, 0.809, 0.918]
    """

    def __init__(self, latency: float = 1 / 30, *, min_cutoff: float | None = None,
                 beta: float = 0.5, d_cutoff: float = 1.0) -> None:
        if min_cutoff is None:
            if latency <= 0:
                raise ValueError(f"latency must be > 0 seconds, got {latency}")
            min_cutoff = 1.0 / (2.0 * math.pi * latency)
        if min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError("min_cutoff and d_cutoff must be > 0 and beta >= 0")
        self.min_cutoff, self.beta, self.d_cutoff = float(min_cutoff), float(beta), \
            float(d_cutoff)
        self.reset()

    def reset(self) -> None:
        """Forget the state (the next sample passes unfiltered)."""
        self._z = self._dx = self._t = None

    @staticmethod
    def _alpha(fc, dt):
        return 1.0 / (1.0 + 1.0 / (2.0 * math.pi * fc * dt))

    def __call__(self, x, t: float) -> np.ndarray:
        """Filter one sample.

        Args:
            x: ``(C,)`` (any shape) values; t: its time in seconds (increasing).

        Returns:
            The filtered values, float64, the shape of ``x``.
        """
        x = np.asarray(x, np.float64)
        if self._z is None or t <= self._t:
            self._z, self._dx, self._t = x.copy(), np.zeros_like(x), float(t)
            return self._z.copy()
        dt = float(t) - self._t
        a_d = self._alpha(self.d_cutoff, dt)
        self._dx = a_d * (x - self._z) / dt + (1.0 - a_d) * self._dx
        fc = self.min_cutoff + self.beta * np.abs(self._dx)
        a = self._alpha(fc, dt)
        self._z = a * x + (1.0 - a) * self._z
        self._t = float(t)
        return self._z.copy()


def one_euro_filter(y, times, **kwargs) -> np.ndarray:
    """:class:`OneEuroFilter` over a whole sequence ``y (T, C)`` at ``times (T,)`` seconds
    (causal: row ``t`` of the result depends on rows ``<= t`` only)."""
    y = np.asarray(y, np.float64)
    f = OneEuroFilter(**kwargs)
    return np.stack([f(row, float(t)) for row, t in zip(y, np.asarray(times), strict=True)]) \
        if len(y) else y.copy()
