"""The matrix exponential for the model device's exact ZOH, without scipy.

Scaling and squaring with the [13/13] Pade approximant: N. J. Higham, "The
scaling and squaring method for the matrix exponential revisited", SIAM J.
Matrix Anal. Appl. 26 (2005) 1179-1193 (Table 2.3 and Algorithm 2.3, degree 13
and its theta_13 = 5.37). The lower degrees Higham uses for small norms only
save work; degree 13 after scaling to ||A||_1 <= theta_13 has the same
backward error bound (2^-53). Measured against scipy.linalg.expm on the
paper's models' ZOH matrices and random ones (tests/test_model_device.py):
within 1e-14 relative. It exists so that a ``model:`` run does not import
scipy.linalg (about 0.2 s of start-up, issue 12).
"""

from __future__ import annotations

import math

import numpy as np

#: Pade [13/13] coefficients b_0..b_13 (Higham 2005, eq. 2.5 with m = 13)
_B = (
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0, 129060195264000.0,
    10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0,
)
_THETA_13 = 5.371920351148152


def expm(a) -> np.ndarray:
    """e^A of a real square matrix A."""
    a = np.array(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError("expm needs a square matrix")
    n = a.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    if not np.all(np.isfinite(a)):
        raise ValueError("expm of a matrix that is not finite")
    def norm1(m):
        return float(np.max(np.sum(np.abs(m), axis=0)))

    a2 = a @ a
    a4 = a2 @ a2
    a6 = a4 @ a2
    # the scaling: Al-Mohy and Higham's sharper bound (SIAM J. Matrix Anal. Appl. 31 (2009) 970-989,
    # Algorithm 3.1 for degree 13): ||A^k||^(1/k) rather than ||A||, which over-scales (and so
    # loses digits in the squarings) for the non-normal companion matrices of stiff models
    a8, a10 = a4 @ a4, a4 @ a6
    eta = max(min(max(norm1(a6) ** (1 / 6), norm1(a8) ** (1 / 8)), max(norm1(a8) ** (1 / 8), norm1(a10) ** (1 / 10))),
              0.0)
    s = max(0, math.ceil(math.log2(eta / _THETA_13))) if eta > _THETA_13 else 0
    if s:
        a, a2, a4, a6 = a / 2.0**s, a2 / 4.0**s, a4 / 16.0**s, a6 / 64.0**s
    b = _B
    ident = np.eye(n)
    u = a @ (a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * ident)
    v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * ident
    r = np.linalg.solve(v - u, v + u)
    for _ in range(s):
        r = r @ r
    return r
