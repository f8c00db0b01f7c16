"""Quasi-random starting points: the unscrambled Sobol sequence (Joe & Kuo's direction numbers, `new-joe-kuo-6.21201`, the first
10 dimensions), for the calibration's multi-start (not the Sobol
variance indices of `jaxfin._sensitivity.sobol_indices`). Point 0 is the origin; `sobol_sequence(n, d, skip)`
returns points skip .. skip + n − 1 (Gray-code order, as `scipy.stats.qmc.Sobol(scramble=False)`)."""

from __future__ import annotations

import numpy as np

_BITS = 30
# (s, a, m_1..m_s) for dimensions 2..10 (dimension 1 is the van der Corput sequence).
_JOE_KUO = (
    (1, 0, (1,)),
    (2, 1, (1, 3)),
    (3, 1, (1, 3, 1)),
    (3, 2, (1, 1, 1)),
    (4, 1, (1, 1, 3, 3)),
    (4, 4, (1, 3, 5, 13)),
    (5, 2, (1, 1, 5, 5, 17)),
    (5, 4, (1, 1, 5, 5, 5)),
    (5, 7, (1, 1, 7, 11, 19)),
)


def _directions(d: int) -> np.ndarray:
    v = np.zeros((d, _BITS), dtype=np.int64)
    v[0] = [1 << (_BITS - 1 - i) for i in range(_BITS)]
    for j in range(1, d):
        s, a, m = _JOE_KUO[j - 1]
        for i in range(_BITS):
            if i < s:
                v[j, i] = m[i] << (_BITS - 1 - i)
            else:
                x = v[j, i - s] ^ (v[j, i - s] >> s)
                for k in range(1, s):
                    if (a >> (s - 1 - k)) & 1:
                        x ^= v[j, i - k]
                v[j, i] = x
    return v


def sobol_sequence(n: int, d: int, skip: int = 0) -> np.ndarray:
    """(n, d) Sobol points in [0, 1)^d, points `skip` .. `skip + n − 1`."""
    if not 1 <= d <= len(_JOE_KUO) + 1:
        raise ValueError(f"sobol: d = {d} dimensions: at most {len(_JOE_KUO) + 1}")
    v = _directions(d)
    x = np.zeros(d, dtype=np.int64)
    out = np.zeros((skip + n, d))
    for i in range(1, skip + n):
        c = (~(i - 1) & i).bit_length() - 1  # the lowest zero bit of i - 1
        x ^= v[:, c]
        out[i] = x / float(1 << _BITS)
    return out[skip:]
