"""The record of a quadratic V = x^T P x (``identity.lyapunov``): written by the search
(:mod:`certify.search.lyapunov`), read by the checker with :func:`P_of_record` alone (numpy only)."""

from __future__ import annotations

import numpy as np

SOURCE = "linearised"
EQUATIONS = {
    "continuous": "A^T P + P A = -(Q + K^T R K), A = df_cl/dx(0), K = -dpi/dx(0), (Q, R) the plant's LQR weights",
    "discrete": "A_d^T P A_d - P = -dt (Q + K^T R K), A_d = I + dt df_cl/dx(0), K = -dpi/dx(0), (Q, R) the plant's LQR weights",
}


def record_of(P: np.ndarray, time: str) -> dict:
    """identity.lyapunov for the matrix P that V holds (its values exact in JSON)."""
    P = np.asarray(P, dtype=np.float64)
    return {"source": SOURCE, "equation": EQUATIONS[time], "P": P.tolist(),
            "eig_P": [float(v) for v in np.linalg.eigvalsh(P)[[0, -1]]]}


def P_of_record(record: dict, n_x: int) -> np.ndarray:
    """The matrix P of an identity.lyapunov record (V = x^T P x, a QuadraticV of it); ValueError when it
    is not one (wrong source or shape, a non-finite or non-symmetric P)."""
    if not isinstance(record, dict) or record.get("source") != SOURCE:
        raise ValueError(f"identity.lyapunov must be a {SOURCE!r} record")
    try:
        P = np.array(record["P"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"identity.lyapunov.P is not a matrix: {e}") from None
    if P.shape != (n_x, n_x) or not np.all(np.isfinite(P)) or not np.array_equal(P, P.T):
        raise ValueError(f"identity.lyapunov.P must be a finite symmetric {n_x} x {n_x} matrix")
    return P
