"""Tiny dense linear algebra written out for the compiled step.

Calling LAPACK for a 5x5 system costs more than the arithmetic; an unrolled
elimination lets XLA fuse the solve into the surrounding step, and vmaps freely.
"""

from ._jax import jnp


def solve_spd(A, b):
    """Solve A x = b for a small symmetric positive-definite A (Gaussian elimination, no pivoting).

    No pivoting is needed for SPD matrices (mass matrices), and the loop is unrolled
    at trace time because the size is static.
    """
    n = A.shape[-1]
    A = [[A[..., i, j] for j in range(n)] for i in range(n)]
    b = [b[..., i] for i in range(n)]
    for k in range(n):
        inv = 1.0 / A[k][k]
        for i in range(k + 1, n):
            factor = A[i][k] * inv
            for j in range(k + 1, n):
                A[i][j] = A[i][j] - factor * A[k][j]
            b[i] = b[i] - factor * b[k]
    x = [None] * n
    for i in reversed(range(n)):
        acc = b[i]
        for j in range(i + 1, n):
            acc = acc - A[i][j] * x[j]
        x[i] = acc / A[i][i]
    return jnp.stack(x, axis=-1)
