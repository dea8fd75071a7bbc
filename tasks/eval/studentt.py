"""Student's t distribution without scipy (the registration job installs no scipy): the
regularised incomplete beta function by its continued fraction, the cdf from it and the
quantile by Newton's method; tested against scipy."""
from __future__ import annotations

import functools
import math
import statistics

__all__ = ["student_t_cdf", "student_t_ppf", "t_quantile"]


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b), by its continued fraction (modified
    Lentz), on the side of ``x`` where the fraction converges fast."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - _betainc(b, a, 1.0 - x)
    log_front = a * math.log(x) + b * math.log1p(-x) - math.log(a) - (math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b))
    tiny, c, d = 1e-300, 1.0, 0.0
    f = None
    for i in range(0, 400):
        m = i // 2
        if i == 0:
            num = 1.0
        elif i % 2 == 0:
            num = m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m))
        else:
            num = -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + num * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + num / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        f = c * d if f is None else f * c * d
        if i > 0 and abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * (f - 1.0)


def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` (> 0, not necessarily whole) degrees of freedom."""
    if not df > 0:
        raise ValueError(f"df={df} must be positive")
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    if df > 1e7:  # indistinguishable from the normal
        return statistics.NormalDist().cdf(t)
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t > 0 else tail


def _t_pdf(t: float, df: float) -> float:
    return math.exp(math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
                    - (df + 1) / 2 * math.log1p(t * t / df))


def student_t_ppf(q: float, df: float) -> float:
    """The ``q`` quantile of Student's t with ``df`` degrees of freedom (Newton's method from a
    Cornish-Fisher start; exact to about 1e-10)."""
    if not 0 < q < 1:
        raise ValueError(f"q={q} must be in (0, 1)")
    if not df > 0:
        raise ValueError(f"df={df} must be positive")
    if q < 0.5:
        return -student_t_ppf(1 - q, df)
    if q == 0.5:
        return 0.0
    z = statistics.NormalDist().inv_cdf(q)
    if df > 1e7:
        return z
    t = z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df ** 2)
    for _ in range(200):
        # in the upper tail the cdf is concave: from below, Newton's steps rise monotonically
        step = (q - student_t_cdf(t, df)) / max(_t_pdf(t, df), 1e-300)
        t = max(t + step, 0.5 * t) if step < 0 else t + step
        if abs(step) <= 1e-12 * max(1.0, abs(t)):
            break
    return t


@functools.lru_cache(maxsize=4096)
def t_quantile(q: float, df: float) -> float:
    """:func:`student_t_ppf`, cached: the intervals ask for a few quantiles many times."""
    return student_t_ppf(q, df)
