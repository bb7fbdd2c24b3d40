"""Scrambled Sobol' points, bit for bit those of ``scipy.stats.qmc.Sobol``.

The ``fast`` preset of ``usnav register slice`` screens the prior box with
``2^m`` scrambled Sobol' points (I. M. Sobol', USSR Comput. Math. Math. Phys.
7(4), 1967; :func:`fusion.mrf.levels.global_level`). SciPy's engine does this,
but importing ``scipy.stats`` for it costs about 0.5 s (``python -X
importtime``) of a command that should start in 3 s or less, and no smaller
library makes the same points. So the few lines of the engine are written here
by hand: :func:`scrambled_sobol` returns exactly
``scipy.stats.qmc.Sobol(d, scramble=True, seed=rng).random_base2(m)`` (SciPy
1.17, checked in tests/fusion/test_sobol.py) and uses ``rng`` as SciPy does: it
spawns one child from the generator's seed sequence and draws the scramble from
the child, so the parent's own stream is not drawn from and a search that goes
on with ``rng`` is unchanged.

The construction follows SciPy's ``_sobol.pyx`` with ``bits = 30``:

- direction numbers from the primitive polynomials and initial numbers ``m_i``
  of S. Joe and F. Y. Kuo (SIAM J. Sci. Comput. 30(5), 2008; the table
  ``new-joe-kuo-6.21201``, the one SciPy ships as
  ``_sobol_direction_numbers.npz``), first dimension all ones, the others by
  the recurrence of P. Bratley and B. L. Fox (ACM TOMS 14(1), 1988);
- linear matrix scramble plus digital shift (J. Matoušek, J. Complexity 14,
  1998; "LMS+shift" in SciPy): per dimension a random 30-bit shift and a random
  lower-triangular bit matrix with unit diagonal that multiplies every
  direction number over GF(2), drawn from the child generator in SciPy's order
  and dtype;
- the points in Gray-code order (I. A. Antonov and V. M. Saleev, 1979): point 0
  is the shift, point ``k`` the shift XOR the direction numbers of the set bits
  of ``k ^ (k >> 1)``, built here by reflecting the first ``2^b`` points.
"""

from __future__ import annotations

import operator

import numpy as np

__all__ = ["MAX_DIM", "direction_numbers", "scrambled_sobol"]

BITS = 30  # SciPy's default ``bits``: 2^30 points at most, uint32 arithmetic

# new-joe-kuo-6.21201, dimensions 2..10, as in the file: degree s, coefficients a, m_1..m_s.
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
MAX_DIM = len(_JOE_KUO) + 1


def _check(d, m) -> tuple[int, int]:
    d, m = operator.index(d), operator.index(m)
    if not 1 <= d <= MAX_DIM:
        raise ValueError(f"Sobol' dimension d={d}: must be between 1 and {MAX_DIM}")
    if not 0 <= m <= BITS:
        raise ValueError(f"Sobol' points 2^m with m={m}: m must be between 0 and {BITS}")
    return d, m


def direction_numbers(d: int) -> np.ndarray:
    """The unscrambled direction numbers, ``(d, 30)`` uint32, as SciPy's ``_initialize_v``.

    Column ``j`` holds ``v_j · 2^(30 − 1 − j)``: bit ``30 − 1 − j`` is the
    leading one of the ``j``-th direction number in each dimension.
    """
    d, _ = _check(d, 0)
    rows = [[1] * BITS]
    for s, a, m_init in _JOE_KUO[:d - 1]:
        poly = 2 * a + 2 ** s + 1
        v = list(m_init)
        for j in range(s, BITS):
            new = v[j - s]
            for k in range(s):
                if (poly >> (s - 1 - k)) & 1:
                    new ^= v[j - k - 1] << (k + 1)
            v.append(new)
        rows.append(v)
    return (np.array(rows, dtype=np.uint64) << np.arange(BITS - 1, -1, -1, dtype=np.uint64)
            ).astype(np.uint32)


def scrambled_sobol(d: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """``2^m`` scrambled Sobol' points in ``[0, 1)^d``, ``(2^m, d)`` float64.

    The same array as ``scipy.stats.qmc.Sobol(d, scramble=True,
    seed=rng).random_base2(m)``, with the same effect on ``rng``: one child
    spawned from its seed sequence, no draw from ``rng`` itself.
    """
    d, m = _check(d, m)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: a numpy.random.Generator is needed, not {type(rng).__name__}")
    bit_generator = rng.bit_generator
    child = np.random.Generator(type(bit_generator)(bit_generator.seed_seq.spawn(1)[0]))
    shift = np.dot(child.integers(2, size=(d, BITS), dtype=np.uint32),
                   2 ** np.arange(BITS, dtype=np.uint32))
    ltm = np.tril(child.integers(2, size=(d, BITS, BITS), dtype=np.uint32)).astype(np.int64)
    ltm[:, np.arange(BITS), np.arange(BITS)] = 1
    # Bit i of a column is its bit 30 − 1 − i; row p of ltm makes bit 30 − 1 − p of the result.
    weights = np.int64(1) << np.arange(BITS - 1, -1, -1, dtype=np.int64)
    v_bits = (direction_numbers(d).astype(np.int64)[:, :, None] >> (BITS - 1 - np.arange(BITS))) & 1
    sv = ((v_bits @ ltm.transpose(0, 2, 1)) & 1) @ weights  # (d, BITS): scrambled directions
    q = np.empty((1 << m, d), dtype=np.int64)
    q[0] = shift
    for b in range(m):
        h = 1 << b
        q[h:2 * h] = q[h - 1::-1] ^ sv[:, b]
    return q.astype(np.float64) * (1.0 / 2 ** BITS)
