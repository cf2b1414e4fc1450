"""The matrix exponential, by scaling and squaring with a Padé approximant (Al-Mohy and Higham, 2009).

The exact maps of :mod:`common.exact_flow` and of the sampled drive are exponentials of small matrices
(a few tens of rows at most), computed when a loop is built. ``scipy.linalg.expm`` computes them by
the same method, but importing ``scipy.linalg`` costs about a quarter of a second (its array-API layer
walks numpy's namespace and loads numpy's testing modules): half of a station's start-up. This module
needs numpy alone. It takes a stack of matrices at once (a loop's maps for every mode and every fraction
of the tick), at about scipy's cost: the paper example's two cores are built in 10 ms against 8 ms with
scipy's, a 256-run sweep's 64 slave models in 0.104 s against 0.112 s.

The method (A. H. Al-Mohy and N. J. Higham, "A new scaling and squaring algorithm for the matrix
exponential", SIAM J. Matrix Anal. Appl. 31(3), 2009, Algorithm 3.1): the Padé approximant
``r_13(A) = q_13(A)^-1 p_13(A)`` is accurate to the unit roundoff of double precision when
``||A^k||^(1/k)`` is within ``theta_13`` for the powers the algorithm names; a larger matrix is scaled
by ``2^-s`` until it is, and the approximant of the scaled matrix squared s times. The powers' norms,
not ``||A||``, choose s, and s is raised only as far as the approximant's backward error asks
(``ell``): a matrix whose norm is far above its spectral radius (a stiff loop) is not over-scaled, whose
squarings would multiply the rounding. The norms are the exact 1-norms: these matrices are small. A
diagonal matrix's exponential is the exponential of its entries.
"""

from __future__ import annotations

import numpy as np

#: The unit roundoff of double precision.
UNIT_ROUNDOFF = 2.0**-53
#: The largest ``||A^k||^(1/k)`` at which the degree-13 approximant is accurate to the unit roundoff.
THETA_13 = 4.25
#: The coefficients b_0 ... b_13 of the numerator p_13(x) = sum b_j x^j (and q_13(x) = p_13(-x)).
PADE_13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
           40840800.0, 960960.0, 16380.0, 182.0, 1.0)
#: The leading coefficient ``(13!)^2 / (26! 27!)`` of the approximant's backward-error series.
ERROR_COEFFICIENT_13 = 1 / 113250775606021113483283660800000000


def expm(a: np.ndarray) -> np.ndarray:
    """The exponential of a square matrix, or of each of a stack of them.

    Each matrix of a stack is scaled and approximated as it would be alone: the stack only shares the
    interpreter's overhead, which is most of the cost for matrices of a few tens of rows. Every matrix
    that is not diagonal is approximated at degree 13; a lower degree (the method's choice for a matrix of
    small norm) would save arithmetic that costs less than its own bookkeeping here.

    Parameters
    ----------
    a : ndarray, shape (..., n, n)
        The matrix, or matrices, real.

    Returns
    -------
    ndarray, shape (..., n, n)
        ``exp`` of each.

    Raises
    ------
    ValueError
        When ``a`` is not a square matrix or a stack of them, holds a value that is not finite, or is so
        large that its exponential, or the powers that scale it, overflow (far beyond any loop's).
    """
    a = np.array(a, dtype=float)
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"expm needs a square matrix or a stack of them, not an array of shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("expm needs a matrix of finite values")
    n = a.shape[-1]
    stack = a.reshape(-1, n, n)
    diagonals = np.diagonal(stack, axis1=1, axis2=2)
    result = np.zeros_like(stack)
    result[:, np.arange(n), np.arange(n)] = np.exp(diagonals)
    full = (stack != diagonals[:, :, None] * np.eye(n)).any(axis=(1, 2))
    if full.any():
        # A lower triangular matrix is taken as the upper triangular transpose: exp(A^T) = exp(A)^T.
        lower = full & ~np.triu(stack, 1).any(axis=(1, 2))
        stack[lower] = stack[lower].transpose(0, 2, 1)
        result[full] = _scaled_and_squared(stack[full])
        result[lower] = result[lower].transpose(0, 2, 1)
    if not np.isfinite(result).all():
        raise ValueError("expm of a matrix this large overflows")
    return result.reshape(a.shape)


def _scaled_and_squared(a: np.ndarray) -> np.ndarray:
    """The exponentials of a stack of matrices that are not diagonal (Algorithm 3.1 at degree 13)."""
    a2 = a @ a
    a4 = a2 @ a2
    a6 = a4 @ a2
    a8 = a4 @ a4
    d6, d8, d10 = _norms(a6) ** (1 / 6), _norms(a8) ** 0.125, _norms(a4 @ a6) ** 0.1
    eta = np.minimum(np.maximum(d6, d8), np.maximum(d8, d10))
    if not np.isfinite(eta).all():
        raise ValueError("expm cannot scale a matrix this large: its powers overflow")
    with np.errstate(divide="ignore"):  # a nilpotent matrix's eta is 0: no scaling
        squarings = np.maximum(0, np.ceil(np.log2(eta / THETA_13))).astype(int)
    squarings += _ell(a * _column(2.0**-squarings))
    scale = _column(2.0**-squarings)
    b = PADE_13
    identity = np.eye(a.shape[-1])
    a, a2, a4, a6 = a * scale, a2 * scale**2, a4 * scale**4, a6 * scale**6
    u = a @ (a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * identity)
    v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * identity
    result = np.linalg.solve(v - u, v + u)
    # An upper triangular matrix's diagonal and first superdiagonal are known in closed form at every
    # squaring (Al-Mohy and Higham's Code Fragment 2.1): set, they keep a stiff loop's fast decay from
    # spreading the rounding of its squarings over the slow entries.
    upper = ~np.tril(a, -1).any(axis=(1, 2))
    diagonal, superdiagonal = np.diagonal(a, axis1=1, axis2=2), np.diagonal(a, 1, axis1=1, axis2=2)
    _set_known_diagonals(result, upper, diagonal, superdiagonal, 1.0)
    for done in range(int(squarings.max(initial=0))):
        more = squarings > done
        result[more] = result[more] @ result[more]
        _set_known_diagonals(result, upper & more, diagonal, superdiagonal, 2.0 ** (done + 1))
    result[upper] = np.triu(result[upper])
    return result


def _set_known_diagonals(result: np.ndarray, which: np.ndarray, diagonal: np.ndarray,
                         superdiagonal: np.ndarray, factor: float) -> None:
    """Set the diagonal and superdiagonal of exp(factor T) for the triangular T (scaled) of ``which``."""
    if not which.any():
        return
    d, t = diagonal[which] * factor, superdiagonal[which] * factor
    rows, n = np.flatnonzero(which)[:, None], d.shape[1]
    result[rows, np.arange(n), np.arange(n)] = np.exp(d)
    # exp of [[l1, t], [0, l2]] has t (e^l2 - e^l1) / (l2 - l1) above its diagonal, written here without
    # cancellation or overflow: t e^hi (1 - e^-gap) / gap, hi the larger of l1, l2, and t e^hi at gap 0.
    high, gap = np.maximum(d[:, :-1], d[:, 1:]), np.abs(d[:, 1:] - d[:, :-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        divided = np.where(gap > 0, -np.expm1(-gap) / gap, 1.0)
    result[rows, np.arange(n - 1), np.arange(1, n)] = t * np.exp(high) * divided


def _norms(a: np.ndarray) -> np.ndarray:
    """The 1-norm of each matrix of a stack: its largest column sum of absolute values."""
    return np.abs(a).sum(axis=-2).max(axis=-1)


def _column(values: np.ndarray) -> np.ndarray:
    """One value per matrix of a stack, shaped to multiply each."""
    return values[:, None, None]


def _ell(a: np.ndarray) -> np.ndarray:
    """How many more squarings each matrix's backward error asks for (0: none)."""
    power = np.abs(a)
    result = np.broadcast_to(np.eye(a.shape[-1]), a.shape)
    exponent = 27
    while exponent:  # |a|^27 by squaring, exactly
        if exponent & 1:
            result = result @ power
        power = power @ power
        exponent >>= 1
    error = ERROR_COEFFICIENT_13 * _norms(result) / _norms(a)
    if not np.isfinite(error).all():
        raise ValueError("expm cannot scale a matrix this large: its powers overflow")
    with np.errstate(divide="ignore"):
        needed = np.ceil(np.log2(error / UNIT_ROUNDOFF) / 26)
    return np.where(error > 0, np.maximum(needed, 0), 0).astype(int)
