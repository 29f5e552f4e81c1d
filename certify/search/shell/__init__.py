"""The decrease of a quadratic V on the shell {rho0 <= V <= rho}, proven in whitened coordinates.

For V(x) = x^T S_true x (recognised by :mod:`certify.quadratic`: float S with |S_true - S|_2 <= err)
and the closed loop written as f_cl(x) = A x + r(x) with A a float matrix (the midpoint of the
Jacobian enclosure at 0; any A is sound, because r is bounded as f_cl - A x with that same A):

**Coordinates.** W solves the generalised symmetric eigenproblem of (N, S) in float64, so that
W^T S W ~ I and W^T N W ~ diag(lambda), with N = S A + A^T S (continuous time) or
N = A_d^T S A_d - S, A_d = I + dt A (discrete time, the Euler step). States are x = W z, an exact
linear bijection for the float matrix W (only its products are rounded, outward). V = z^T G z
with G = W^T S_true W; |G - I|_2 <= delta is bounded soundly (interval products plus err |W|_F^2),
so the shell lies in {r0 <= |z|^2 <= r1}, r0 = rho0 / (1 + delta), r1 = rho / (1 - delta).

**The decrease on a z-box Z** (only the states x = W z inside the state box B count):

- continuous time: Vdot = 2 x^T S_true f(x) = z^T M z + 2 z . p(z) + e, with M = W^T N W
  (enclosed by interval products), p(z) = W^T S r(W z), |e| <= 2 err |x| |f(x)|;
- discrete time (fused): V(x+) - V(x) = (x+ - x)^T S_true (x+ + x) with x+ = A_d x + r_d(x), equal to
  z^T M z + 2 z . p(z) + r_d^T S r_d + e, p(z) = W^T A_d^T S r_d(W z), |e| <= err (|x+|^2 + |x|^2);
  and x+ must lie in B (its enclosure A_d W Z + r_d is checked).

M <= diag(m) with m_i = sup M_ii + |offdiag(M)|_F (Weyl), and p(z) lies in the interval P given by
the mean-value form of r about a centre x_c in X = (W Z) cap B: r(x) = r(x_c) + J (x - x_c), J in
Dr(X) = Df_cl(X) - A (first-order jets), x - x_c = W (z - z_c) + (W z_c - x_c). As Dr = O(|x|), P's
radius is O(|x| w), against V ~ |z|^2: the ratio Vdot / V has an error O(w) that does not grow near 0,
so boxes need not shrink towards the inner sphere. With an S-procedure multiplier nu (nu >= 0:
|z|^2 >= r0 on the shell; nu <= 0: |z|^2 <= r1), each box proves

    sup_{z in Z, x = W z in B, r0 <= |z|^2 <= r1} [Vdot + kappa V]
        <= sum_i sup_{z_i in Z_i, p_i in P_i} [(m_i + kappa (1 + delta) + nu) z_i^2 + 2 z_i p_i] - nu r_nu + e_max < 0,

each one-dimensional supremum in closed form (a concave or convex parabola on an interval, at the
end points or at its vertex), rounded outward; the best of a few nu is kept. Boxes are also
contracted to the states of B (interval constraint propagation through the rows of x = W z): a box
whose contraction is empty holds no state of B.

**The cubic curvature bound** (continuous time, :mod:`certify.cubic`; ``ShellSettings.cubic``). The
Hessian H0 of f_cl at 0 contributes the cubic c(z) = sum_m z_m z^T C_m z (C = K W^T H0 W) to 2 z.p.
An SOS program, verified in the checker's arithmetic (:mod:`certify.check_cubic`), proves once per
shell z^T diag(m) z + c(z) <= z^T diag(d) z on the ball |z|^2 <= r1 (d >= m: the concavity given
up), so Vdot + kappa V <= z^T diag(d) z + 2 z.K r3(W z) + e on the shell, r3(x) = r(x) - H0[x, x] / 2.
The boxes' model (iv) expands r3 like (iii) about z_2: only the Hessian's change H - H0 over the box
is left to the |.| h h remainder, where (iii) bounds all of K H. Also on the saturation split's f_u
when no input is at a limit at 0 (then f_u = f_cl near 0). (UAV LQR at 0.03, 120 s: undecided 2.8%
without, 0.44% with; results/cubic_2026-12-15.jsonl.)

**The third-order model (v)** (``ShellSettings.third``, ``certify.run --shell-third`` / ``--no-shell-third``;
by default on when pi is curved, :func:`pi_is_curved`; certify.check_shell replays it). Model (iii)
bounds f's Hessian H over the whole box and charges |K H| h h / 2 to the remainder;
for a tanh pi that enclosure is ~15 x the sampled range (the dependency across the units). Model (v)
takes the Hessian H2 at the point z_2 instead, exactly (point jets), and bounds only the third-order
Lagrange remainder: p = K r(x_2) + K D dz + K H2[dz, dz] / 2 + K R3 with
|(K R3)_m| <= sum_ijl |(K T)_mijl| h_i h_j h_l / 6, T enclosing f's third derivatives in z over the box
(third-order jets, :mod:`certify.jets`, seeded with W; full tensors: one interval direction W dz loses
100-350 x on the Reptile UAV, the tensor 2-4.5 x). In 2 z.p the quadratic term is
dz^T (sum_m z_2,m G_m) dz (kept in the per-coordinate forms) + sum_m dz_m dz^T G_m dz (bounded by
sum_m h_m sum_ij |G_mij| h_i h_j), G = K H2; with the cubic bound also for r3 (G = K (H2 - H0)). Only on
boxes the other models leave open. Reptile-adapted UAV: the shell [0.0015, 0.0017] in 1 box (whole
ball's Taylor model; 5885 boxes without; [0.0013, 0.0015] also 1 box, 3431 without), [0.00166, 0.00226] in
7301 boxes / 32 s against 24813 / 52 s (2 cores; benchmarks/third_order.py,
results/third_order_2026-12-24.jsonl; a tanh layer's third derivatives kept factored, certify.jets).
For an affine pi (UAV LQR) it closes no more boxes and costs 2.4 x the time, so it is off there.

**The partition.** Branch-and-bound over z-boxes covering [-sqrt(r1), sqrt(r1)]^n: a box is closed
when min |z|^2 > r1 (rule ``above``), max |z|^2 < r0 (``below``), its contraction to B is empty
(``outside``) or the inequality above holds (``proven``); else it is bisected along the coordinate
with the largest slack contribution (coefficient x width), not the widest. ``verified`` only when
every box closed; a box's centre (and random states in undecided ones) are evaluated in float64,
and a state of the shell inside B with Vdot >= 0 ends the search ``falsified``. With ``record`` the
partition is kept as a bisection tree of z-boxes with the cut of each split (:class:`ZTree`), for
the proof file (certify.proof) and the checker (certify.check_shell).

**The saturation split** (continuous time, pi = clamp(affine): :mod:`certify.shell_sat`). With
f_cl = f_u + G d exactly (f_u the loop without clamps, d = sat(v) - v), p = K r_u + K G d: the models
above are built from f_u (smooth, so the second-order model holds on every box) and K G d, enclosed per
box from v's range over Z cap {|z|^2 <= r1}, is added to each model's interval P. Only the shell's
states count, as everywhere here. The split is tried only on boxes where v's range over W Z may cross
a limit (elsewhere f_cl = f_u on W Z and the plain bound, pi's nodes clipped to that range, is the same
model); the plain bound (f_cl itself) is also computed where an input may saturate and the split proves
nothing. A box closed by the split has rule ``saturation``.

**The stack** (:func:`prove_stacked`, ``ShellSettings.stack``). {rho0 <= V <= rho} is the union of
the shells [rho_k, rho_(k+1)] of geometric levels rho0 = rho_0 < ... < rho_K = rho with ratios <=
``stack``, each proven with its own partition; a level search (certify.roa) keeps a proven lower level's
stack and proves only the shells above it. Thin shells cost less than the thick one: a box must
bound the decrease at every radius it spans, and the multiplier nu >= 0 (|z|^2 >= r0) gains little
where r0 << r1 (UAV LQR on [0.00867, 0.069]: 11087 boxes as one shell, 7066 as six shells of ratio
sqrt 2).

The bounds of one batch of boxes come from :meth:`ShellProblem.bound` alone (one place to swap in
another enclosure of Dr and r, e.g. linear relaxations).

Modules: :mod:`.problem` (the problem and its bounds), :mod:`.tree` (the z-partition),
:mod:`.drivers` (the proof over a shell and a stack of shells), :mod:`.kernels` (sound small kernels),
:mod:`.sat` (the saturation split).
"""

from certify.search.shell.drivers import prove_shell, prove_stacked, stack_levels, verified_prefix
from certify.search.shell.kernels import parabola_sup
from certify.certificate.format import SHELL_METHOD as METHOD, SHELL_RULES
from certify.search.shell.problem import ShellProblem, ShellResult, ShellSettings, pi_is_curved
from certify.search.shell.tree import ZTree, bisect_open, finish

__all__ = ["METHOD", "SHELL_RULES", "ShellProblem", "ShellResult", "ShellSettings", "ZTree", "bisect_open", "finish",
           "parabola_sup", "pi_is_curved", "prove_shell", "prove_stacked", "stack_levels", "verified_prefix"]
