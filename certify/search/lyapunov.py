"""A quadratic Lyapunov candidate from the closed loop's linearisation: pi's linearised cost-to-go.

The region-of-attraction proofs that reach 7-12 states (the shell proof, :mod:`certify.search.shell`) need
a quadratic V; a checkpoint's learned V is a network. For such a checkpoint ``certify.run
--lyapunov linearised`` certifies the same closed loop x' = f(x, sat(pi(x)); xi) with

    V(x) = x^T P x,   continuous:  A^T P + P A = -(Q + K^T R K),
                      discrete:    A_d^T P A_d - P = -dt (Q + K^T R K),   A_d = I + dt A,

A = df_cl/dx (x = 0, pi's Jacobian included), K = -dpi/dx (x = 0), (Q, R) the plant's LQR weights
(the caller's: ``certify.run`` passes :func:`train.lqr.weights`, Bryson's rule on the box and the
input range). P is the cost-to-go of
pi's linearisation for the LQR's cost, so for the LQR controller of the same weights it is the
Riccati solution S, the LQR's own V. Any positive definite P is a sound candidate: what the proofs
show holds for the V they were given, and the certificate stores P (identity.lyapunov) so that
certify.check rebuilds the same V (the commands make V = train.nets.QuadraticV(P): this module, library
code, imports no train module).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import torch

from certify.kernels.quadform import EQUATIONS, SOURCE, P_of_record, record_of  # noqa: F401  (the record's format)

if TYPE_CHECKING:
    from certify.bounds.closedloop import ClosedLoop

DTYPE = torch.float64



class NotHurwitz(ValueError):
    """pi's linearisation is not stable: no quadratic V of this kind exists."""


def linearised_P(cl: ClosedLoop, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """P of the module docstring for ``cl`` and the weights (Q, R) (float64, symmetric, positive
    definite); NotHurwitz when the linearisation A (continuous) or A_d (discrete) is not stable."""
    x0 = torch.zeros(cl.n_x, dtype=DTYPE)
    A = torch.func.jacrev(lambda x: cl.f64(x[None])[0])(x0).detach().numpy()
    K = -torch.func.jacrev(lambda x: cl.u64(x[None])[0])(x0).detach().numpy()
    C = Q + K.T @ R @ K
    if cl.time == "continuous":
        worst = float(np.linalg.eigvals(A).real.max())
        if not worst < 0:
            raise NotHurwitz(f"pi's linearisation is not stable (largest real part of an eigenvalue {worst:.3g})")
        P = scipy.linalg.solve_continuous_lyapunov(A.T, -C)
    else:
        Ad = np.eye(cl.n_x) + cl.dt * A
        worst = float(np.abs(np.linalg.eigvals(Ad)).max())
        if not worst < 1:
            raise NotHurwitz(f"pi's linearised Euler step is not stable (spectral radius {worst:.6g})")
        P = scipy.linalg.solve_discrete_lyapunov(Ad.T, cl.dt * C)
    P = 0.5 * (P + P.T)
    if not float(np.linalg.eigvalsh(P)[0]) > 0:  # (a stable A gives a positive definite P; rounding may not)
        raise NotHurwitz("the Lyapunov equation's solution is not positive definite in float64")
    return P
