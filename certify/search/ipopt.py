"""CasADi/IPOPT on torch functions: minimise obj(x) s.t. cons(x) >= 0, lo <= x <= hi.

The functions are plain float64 torch callables (any module: no symbolic rewrite needed); CasADi
sees them as a ``Callback`` whose Jacobian comes from torch autograd, and IPOPT runs with a
limited-memory Hessian. Used only to *search* (upper limits, counterexamples): every point it
returns is re-evaluated by the caller before it is used as a witness.

:func:`minimise_batched` solves all starts as one separable problem (the sum of the objectives,
every start's constraints): each IPOPT iteration evaluates the starts in one batched torch call,
and the Jacobian is block-diagonal (row i of every start from one backward pass), so k starts
cost about as much as the slowest one instead of their sum.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np
import torch

Fn = Callable[[torch.Tensor], torch.Tensor]  # (n,) float64 -> (k,) outputs [objective, constraints...]


def minimise(fn: Fn, n_cons: int, starts: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             max_iter: int = 100) -> list[np.ndarray]:
    """Run IPOPT from each start, one at a time (one solver for all); fn(x) = [objective, c_1, ...,
    c_k] with c_i(x) >= 0 wanted. Returns the final iterates (feasible or not: the caller checks)."""
    starts = np.asarray(starts)
    if starts.shape[0] == 0:
        return []

    def one(X: torch.Tensor) -> torch.Tensor:
        return fn(X[0]).unsqueeze(0)

    solve = _solver(one, n_cons, 1, starts.shape[1], lo, hi, max_iter)
    return [solve(x0[None, :])[0] for x0 in starts]


BatchFn = Callable[[torch.Tensor], torch.Tensor]  # (k, n) float64 -> (k, m) outputs per start


class _BatchCallback(ca.Callback):
    """X (k n) -> fn(X) (k m), flattened start by start; Jacobian block-diagonal by autograd."""

    def __init__(self, name: str, fn: BatchFn, k: int, n: int, m: int):
        ca.Callback.__init__(self)
        self.fn, self.k, self.n, self.m = fn, k, n, m
        self._jac = None
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.k * self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.k * self.m, 1)

    def _x(self, arg) -> torch.Tensor:
        return torch.as_tensor(np.asarray(arg, dtype=np.float64).reshape(self.k, self.n))

    def eval(self, arg):
        with torch.no_grad():
            y = self.fn(self._x(arg[0]))
        return [ca.DM(np.nan_to_num(y.detach().numpy().reshape(-1), nan=1e30))]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _BatchJacobian(name, self, opts)
        return self._jac


class _BatchJacobian(ca.Callback):
    """(X, fn(X)) -> d fn / dX: output i of start j depends on start j only, so the sum over the
    starts of output i has, as its gradient, row i of every start's Jacobian (m backward passes)."""

    def __init__(self, name: str, parent: _BatchCallback, opts: dict):
        ca.Callback.__init__(self)
        self.p = parent
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        p = self.p
        return ca.Sparsity.dense(p.k * p.n, 1) if i == 0 else ca.Sparsity.dense(p.k * p.m, 1)

    def get_sparsity_out(self, i):
        p = self.p
        return ca.Sparsity.dense(p.k * p.m, p.k * p.n)

    def eval(self, arg):
        p = self.p
        x = p._x(arg[0]).requires_grad_(True)
        with torch.enable_grad():
            y = p.fn(x)
            rows = [torch.autograd.grad(y[:, i].sum(), x, retain_graph=i + 1 < p.m, allow_unused=True)[0] for i in range(p.m)]
        J = np.zeros((p.k, p.m, p.k, p.n))
        for i, r in enumerate(rows):
            r = torch.zeros(p.k, p.n, dtype=torch.float64) if r is None else r.detach()
            J[np.arange(p.k), i, np.arange(p.k), :] = np.nan_to_num(r.numpy())
        return [ca.DM(J.reshape(p.k * p.m, p.k * p.n))]


def _solver(fn: BatchFn, n_cons: int, k: int, n: int, lo: np.ndarray, hi: np.ndarray, max_iter: int):
    """An IPOPT solver of the separable problem of k starts (module docstring): starts (k, n) ->
    final iterates (k, n)."""
    m = 1 + n_cons
    cb = _BatchCallback("torch_batch_fn", fn, k, n, m)
    x = ca.MX.sym("x", k * n)
    y = ca.reshape(cb(x), m, k)  # column j: start j's outputs (CasADi reshapes column-major)
    g = ca.vec(y[1:, :]) if n_cons else ca.MX(0, 1)
    nlp = {"x": x, "f": ca.sum2(y[0, :]), "g": g}
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
            "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-8}
    solver = ca.nlpsol("solver_batched", "ipopt", nlp, opts)
    bounds = {"lbx": np.tile(lo, k), "ubx": np.tile(hi, k), "lbg": np.zeros(k * n_cons), "ubg": np.full(k * n_cons, np.inf)}

    def solve(starts: np.ndarray) -> np.ndarray:
        res = solver(x0=starts.reshape(-1), **bounds)
        return np.asarray(res["x"], dtype=np.float64).reshape(k, n)

    solve.callback = cb  # CasADi keeps no Python reference to the callback: hold it with the solver
    return solve


def minimise_batched(fn: BatchFn, n_cons: int, starts: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     max_iter: int = 100) -> list[np.ndarray]:
    """IPOPT from every start at once (module docstring); fn(X) = [objective, c_1, ..., c_m] per
    start (rows), c_i >= 0 wanted. Returns each start's final iterate (the caller checks them)."""
    starts = np.asarray(starts)
    if starts.shape[0] == 0:
        return []
    return list(_solver(fn, n_cons, starts.shape[0], starts.shape[1], lo, hi, max_iter)(starts))
