"""The checker's matrix rules for the proven core (:mod:`certify.check`), in numpy.

Written again from the argument of certify.search.core (none of its code is imported): for the
ellipsoid E_c = {x^T P x <= c} and a box B, a rate gamma_b > 0 with
lambda_max(A^T P + P A) <= -gamma_b for every Jacobian A = Df(x), x in B and E_c.

- :func:`congruence_rate`: for any float matrix T (a congruence; T ~ (-N_c)^(-1/2) makes it
  sharp), if mu >= lambda_max(T^T N T) for every N of the box and mu < 0, then N <= mu (T T^T)^-1
  and lambda_max(N) <= mu / ||T||_2^2. mu is the eigenvalue of the float centre term plus
  ||Z + Z^T||_2 for an entrywise bound Z >= 0 of one triangle of everything else (perturbation and
  rounding), plus the norm s of any further symmetric term. (A singular T cannot pass: then
  lambda_max(T^T N T) >= 0 <= mu.)
- :func:`interval_rate` ('interval' boxes): A = A_c + Delta, |Delta| <= D from the Jacobian's
  interval; |T^T P Delta T| <= |T^T P| D |T|.
- :func:`discrete_rate` ('interval' boxes, discrete time): lambda_max(A_d^T P A_d - P) <= -gamma_b
  for A_d = I + dt A, A in the enclosure: A_d = A_dc + E with |E| <= dt D (plus A_dc's rounding),
  T^T N T = T^T N_c T + (T^T A_dc^T P)(E T) + (.)^T + (E T)^T P (E T), the last two bounded
  entrywise by |T^T A_dc^T P| |E| |T| (one triangle) and (|E| |T|)^T |P| (|E| |T|) / 2 (half of it,
  as Z + Z^T is charged).
- :func:`taylor_rate` ('taylor' boxes): with p in B and E_c and t = x - p,
  Df(x) = Df(p) + sum_k t_k H_k (H_k the Hessian slices averaged along [p, x], inside their
  enclosure Hc_k +- Hr_k); the signed terms S_k = sym(T^T P Hc_k T) are kept together:
  ||sum_k t_k S_k|| <= min(sum_k |t_k| ||S_k||, ||sum_k x_k S_k|| + ||sum_k p_k S_k||), the middle
  one over x = C z, |z|^2 <= scale c (:func:`ellipsoid_factor`) bounded by
  sqrt(scale c) sqrt(lambda_max(sum_j S'_j^2)), S'_j = sum_k C_kj S_k (Cauchy-Schwarz).

Every float product is charged its a-priori rounding (gamma_n |a| |b|, with u doubled and two
extra terms, as certify.kernels.arith), eigenvalues and spectral norms a relative 1e-9 of the
Frobenius norm.
"""

from __future__ import annotations

import numpy as np

EPS = 2.0**-52
SLACK = 1e-9


def _g(n: int) -> float:
    k = (n + 2) * EPS
    return k / (1 - k)


def _fro(M: np.ndarray) -> np.ndarray:
    return np.sqrt((M * M).sum(axis=(-2, -1)))


def _norm2(M: np.ndarray) -> np.ndarray:
    """Upper bound of the spectral norm of each matrix (its rounding included)."""
    return np.linalg.norm(M, 2, axis=(-2, -1)) * (1 + SLACK) + SLACK * _fro(M)


def _norm2_nonneg(M: np.ndarray) -> np.ndarray:
    """Upper bound of the spectral norm of each nonnegative matrix: min(Frobenius, sqrt(||M||_1 ||M||_inf))."""
    holder = np.sqrt(M.sum(-2).max(-1) * M.sum(-1).max(-1))
    return np.minimum(_fro(M), holder) * (1 + SLACK)


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def centre_radius(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(c, r) with [lo, hi] inside [c - r, c + r] (rounded outward); inf or NaN stay so."""
    c = 0.5 * lo + 0.5 * hi
    r = np.nextafter(np.maximum(hi - c, c - lo), np.inf) * (1 + 4 * EPS) + 1e-300
    return c, r


def congruence(Nc: np.ndarray) -> np.ndarray:
    """T ~ (-N_c)^(-1/2) per box (any float matrix is sound: it only enters a congruence)."""
    Nc = np.nan_to_num(Nc, nan=0.0, posinf=0.0, neginf=0.0)
    w, U = np.linalg.eigh(-_sym(Nc))
    w = np.maximum(w, 1e-12 * np.maximum(np.abs(w).max(-1, keepdims=True), 1e-300))
    return (U * (1.0 / np.sqrt(w))[..., None, :]) @ np.swapaxes(U, -1, -2)


def congruence_rate(T: np.ndarray, K: np.ndarray, Z: np.ndarray, s: np.ndarray | float = 0.0) -> np.ndarray:
    """gamma_b (> 0 proven; otherwise <= 0 or NaN) from the float centre term K = T^T N_c T, the
    entrywise bound Z of one triangle of the rest, and s (module docstring)."""
    ok = np.isfinite(K).all(axis=(-2, -1)) & np.isfinite(Z).all(axis=(-2, -1)) & np.isfinite(s)
    Ks = np.nan_to_num(_sym(K), nan=0.0, posinf=0.0, neginf=0.0)
    Zs = np.nan_to_num(Z + np.swapaxes(Z, -1, -2), nan=0.0, posinf=0.0, neginf=0.0)
    mu = np.linalg.eigvalsh(Ks)[..., -1] + SLACK * _fro(Ks) + (_norm2_nonneg(Zs) + np.nan_to_num(s)) * (1 + SLACK)
    sig = _norm2(T)
    rate = np.where(mu < 0, -mu / (sig * sig) * (1 - SLACK), -np.abs(mu))
    return np.where(ok, rate, np.nan)


def _centre_terms(P: np.ndarray, Ac: np.ndarray):
    """T, |T|, |T^T P| bounded, K = T^T (A_c^T P + P A_c) T in float and one triangle's rounding bound."""
    n = P.shape[0]
    g = _g(n)
    M = P @ Ac
    T = congruence(M + np.swapaxes(M, -1, -2))
    Ta = np.abs(T)
    TtP = np.swapaxes(T, -1, -2) @ P
    U = (np.abs(TtP) + g * (np.swapaxes(Ta, -1, -2) @ np.abs(P))) * (1 + 2 * g)  # >= |T^T P|
    Y = (TtP @ Ac) @ T  # T^T P A_c T: three rounded products
    K = Y + np.swapaxes(Y, -1, -2)
    round_K = (5 * g) * ((U @ np.abs(Ac)) @ Ta)  # the three products and the sum, one triangle
    return T, Ta, TtP, U, K, round_K, g


def interval_rate(Alo: np.ndarray, Ahi: np.ndarray, P: np.ndarray) -> np.ndarray:
    """gamma_b per box for the Jacobian enclosures [Alo, Ahi] (B, n, n) ('interval' rule)."""
    Ac, D = centre_radius(Alo, Ahi)
    T, Ta, _, U, K, round_K, g = _centre_terms(P, Ac)
    Z = (round_K + (U @ D) @ Ta) * (1 + 8 * g)
    return congruence_rate(T, K, Z)


def ellipsoid_factor(P: np.ndarray) -> tuple[np.ndarray, float]:
    """(C, scale): every x with x^T P x <= c is C z with |z|^2 <= scale c (C a float factor of P^-1;
    x^T P x = z^T (C^T P C) z >= lambda |z|^2, lambda bounded below with the rounding of C^T P C)."""
    n = P.shape[0]
    C = np.linalg.cholesky(np.linalg.inv(P))
    G = C.T @ P @ C
    g = _g(2 * n)
    err = 2.5 * g * _fro(np.abs(C).T @ np.abs(P) @ np.abs(C))
    lam = float(np.linalg.eigvalsh(_sym(G))[0]) - SLACK * float(_fro(G)) - float(err)
    if not lam > 0:
        raise ArithmeticError("P is not positive definite enough for the ellipsoid factor")
    return C, 1.0 / lam


def support(A: np.ndarray, ell: tuple[np.ndarray, float], c: float) -> np.ndarray:
    """Upper bounds of max |a_i^T x| over E_c for the rows a_i of A (k, n) (float A exact)."""
    C, scale = ell
    n = C.shape[0]
    v = A @ C
    err = _g(n) * (np.abs(A) @ np.abs(C))
    return (np.sqrt(((np.abs(v) + err) ** 2).sum(-1)) * (1 + SLACK) + 1e-300) * np.sqrt(c * scale) * (1 + SLACK)


def _map_norm(S: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Per box, an upper bound of sup_{|z| <= 1} ||sum_k (C z)_k S_k||_2 for symmetric S (B, k, n, n)."""
    B, k, n, _ = S.shape
    g = _g(k + 2 * n)
    Sp = np.einsum("kj,bkim->bjim", C, S)
    err = g * np.einsum("kj,bkim->bjim", np.abs(C), np.abs(S)) * (1 + 2 * g)  # |fl(S'_j) - S'_j|
    err_norm = np.sqrt((_fro(err) ** 2).sum(-1))  # >= sup_{|z| <= 1} ||sum_j z_j E_j||_F
    Smat = np.swapaxes(Sp.reshape(B, k, n * n), -1, -2)
    frob = _norm2(Smat)
    G = np.einsum("bjim,bjml->bil", Sp, Sp)
    Ga = np.einsum("bjim,bjml->bil", np.abs(Sp), np.abs(Sp))
    lam = np.linalg.eigvalsh(_sym(G))[..., -1] + SLACK * _fro(G) + 2 * g * _fro(Ga)
    cs = np.sqrt(np.maximum(lam, 0.0)) * (1 + SLACK)
    return (np.minimum(frob, cs) + err_norm) * (1 + SLACK)


def taylor_rate(Jlo: np.ndarray, Jhi: np.ndarray, Hlo: np.ndarray, Hhi: np.ndarray, p: np.ndarray, lo: np.ndarray,
                hi: np.ndarray, P: np.ndarray, c: float, ell: tuple[np.ndarray, float]) -> np.ndarray:
    """gamma_b per box from the Jacobian at p ([Jlo, Jhi] (B, n, n)), the Hessian's enclosure over
    the box ([Hlo, Hhi] (B, n_out, n_j, n_k), d (Df)_{oj} / d x_k) and p in the box and E_c (the
    caller proves that) ('taylor' rule)."""
    n = P.shape[0]
    Ac, Dp = centre_radius(Jlo, Jhi)
    Hc, Hr = centre_radius(Hlo, Hhi)
    h = np.nextafter(np.maximum(hi - p, p - lo), np.inf) * (1 + 4 * EPS)  # |t_k| <= h_k
    D = (Dp + np.einsum("bojk,bk->boj", Hr, h)) * (1 + 2 * _g(n))
    T, Ta, TtP, U, K, round_K, g = _centre_terms(P, Ac)
    Yk = np.einsum("bio,bojk,bjm->bkim", TtP, Hc, T)  # T^T P Hc_k T (float)
    S = Yk + np.swapaxes(Yk, -1, -2)
    round_S = (5 * g) * np.einsum("bio,bojk,bk,bjm->bim", U, np.abs(Hc), h, Ta)  # sum_k h_k |fl - exact| of one triangle
    Z = (round_K + round_S + (U @ D) @ Ta) * (1 + 8 * g)
    s_box = (h * _norm2(S)).sum(-1) * (1 + 2 * _g(n))
    C, scale = ell
    Sp = np.einsum("bk,bkim->bim", p, S)
    sp_err = _g(n) * _fro(np.einsum("bk,bkim->bim", np.abs(p), np.abs(S)))
    s_ell = _map_norm(S, C) * np.sqrt(c * scale) * (1 + SLACK) + _norm2(Sp) + sp_err
    extra = np.minimum(s_box, s_ell) * (1 + 4 * n * EPS)
    return congruence_rate(T, K, Z, extra)


def discrete_rate(Alo: np.ndarray, Ahi: np.ndarray, P: np.ndarray, dt: float) -> np.ndarray:
    """gamma_b per box for the Jacobian enclosures [Alo, Ahi] (B, n, n) of f, discrete time with the
    Euler map x + dt f(x) ('interval' rule; module docstring)."""
    n = P.shape[0]
    g = _g(2 * n + 2)
    Ac, D = centre_radius(Alo, Ahi)
    Adc = np.eye(n) + dt * Ac
    E = (dt * D + 2 * EPS * (1 + dt * np.abs(Ac))) * (1 + 4 * EPS)  # |A_d - A_dc|, A_dc's rounding included
    Pa, Ada = np.abs(P), np.abs(Adc)
    AtP = np.swapaxes(Adc, -1, -2) @ P
    Nc = _sym(AtP @ Adc - P)
    RN = g * (np.swapaxes(Ada, -1, -2) @ Pa @ Ada + Pa) * (1 + 2 * g)  # |fl(N_c) - N_c| entrywise
    T = congruence(Nc)
    Ta, Tt = np.abs(T), np.swapaxes(T, -1, -2)
    W = Tt @ AtP
    U = (np.abs(W) + 2 * g * (np.swapaxes(Ta, -1, -2) @ np.swapaxes(Ada, -1, -2) @ Pa)) * (1 + 2 * g)  # >= |T^T A_dc^T P|
    K = Tt @ Nc @ T
    ET = E @ Ta
    round_K = 3 * g * (np.swapaxes(Ta, -1, -2) @ np.abs(Nc) @ Ta)  # the two products forming K
    Z = (np.swapaxes(Ta, -1, -2) @ RN @ Ta + round_K + U @ ET + 0.5 * np.swapaxes(ET, -1, -2) @ Pa @ ET) * (1 + 8 * g)
    return congruence_rate(T, K, Z)
