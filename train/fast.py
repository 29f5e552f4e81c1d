"""Fused D-learning steps: the losses of V, D and pi and their parameter gradients from
hand-written forward and backward passes of the small MLPs, in buffers allocated once per phase,
without autograd (``DLearningSettings.kernels = "fused"``; :func:`train.dlearning.iteration`).

An MLP with layers k = 1..L, h_0 its input, act = tanh or ReLU:
  forward   a_k = h_{k-1} W_k^T + b_k,   h_k = act(a_k) (k < L),   h_L = a_L
  backward  G_L = dL/da_L,   dL/dW_k = G_k^T h_{k-1},   dL/db_k = sum_i G_k,
            G_{k-1} = (G_k W_k) * act'(a_{k-1}),   tanh' = 1 - h^2,   ReLU' = [h > 0],
            dL/dh_0 = G_1 W_1   (pi's step backpropagates through D to its action input).
Per phase, what does not change between its Adam steps is computed once: the scaled inputs
z = x / x_scale, eps |z|^2 of V, D's inputs; in the pi phase D is frozen and x fixed, so D's
first layer on the state, z W_z^T + b_1, is one product (affine D: all of h(z)). phi(0) and g(0)
are the batch's last row (a zero state appended) instead of a separate pass; the loss heads'
derivatives are written out below beside the loss they differentiate (train/losses.py); V's
backward pass skips the rows where L_V's ReLUs give dL/dV = 0 (:class:`VStep`).

The computation equals the autograd path's up to float rounding (different summation orders,
1/(|z|^2 + lam) multiplied instead of divided), except that the gradient of phi's and g's output
bias, which cancels in phi(z) - phi(0) and g(z) - g(0), is set to its exact value 0 (autograd's is
rounding noise, which Adam turns into steps of about lr on a weight without effect).
tests/test_fast.py compares losses and gradients with autograd's in float64 and short float32
iterations; benchmarks/dlearning_kernels_outcomes.py compares training outcomes over seeds.
Shapes: a leading task dimension N on everything; N = 1 runs 2-D ``addmm``/``mm`` on the task's
views, N > 1 ``baddbmm``/``bmm``.
"""

from __future__ import annotations

import torch
from torch import nn

from train import losses

_aten = torch.ops.aten


def _affine(out: torch.Tensor, b: torch.Tensor, h: torch.Tensor, W: torch.Tensor) -> None:
    """out = h W^T + b  (out (N, R, o), b (N, o), h (N, R, i), W (N, o, i))."""
    if out.shape[0] == 1:
        torch.addmm(b[0], h[0], W[0].t(), out=out[0])
    else:
        torch.baddbmm(b.unsqueeze(1), h, W.transpose(1, 2), out=out)


def _mm(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """out = a @ b per task."""
    if out.shape[0] == 1:
        torch.mm(a[0], b[0], out=out[0])
    else:
        torch.bmm(a, b, out=out)


class _MLP:
    """The Linear layers of one ``nn.Sequential`` MLP bound to stacked parameters (weights
    (N, out, in), biases (N, out), the tensors Adam updates in place), with activation and
    gradient buffers for a fixed number of rows R."""

    def __init__(self, seq: nn.Sequential, prefix: str, params: dict[str, torch.Tensor], rows: int):
        names = [n for n, m in seq.named_children() if isinstance(m, nn.Linear)]
        acts = {type(m) for m in seq if not isinstance(m, nn.Linear)}
        if acts - {nn.Tanh, nn.ReLU} or len(acts) > 1 or len(names) * 2 - 1 != len(seq):
            raise ValueError(f"fused kernels take Linear/Tanh or Linear/ReLU stacks, got {seq}")
        self.tanh = acts == {nn.Tanh}
        self.keys = [(f"{prefix}{n}.weight", f"{prefix}{n}.bias") for n in names]
        # detached views of the leaves: Adam's in-place updates show, no autograd graph is built
        self.W = [params[w].detach() for w, _ in self.keys]
        self.b = [params[b].detach() for _, b in self.keys]
        N, dt = self.W[0].shape[0], self.W[0].dtype
        self.h = [torch.empty(N, rows, W.shape[1], dtype=dt) for W in self.W]  # h_1 .. h_L (h_L = output)
        self.G = [torch.empty(N, rows, W.shape[2], dtype=dt) for W in self.W[1:]]  # G_1 .. G_{L-1}
        self.gW = [torch.empty_like(W) for W in self.W]
        self.gb = [torch.empty_like(b) for b in self.b]

    def grads(self) -> dict[str, torch.Tensor]:
        return {k: g for (kw, kb), gW, gb in zip(self.keys, self.gW, self.gb) for k, g in ((kw, gW), (kb, gb))}

    def forward(self, h0: torch.Tensor, a1: torch.Tensor | None = None, W1: torch.Tensor | None = None) -> torch.Tensor:
        """h_L for input h0 (N, R, in); with ``a1`` and ``W1`` given, a_1 = a1 + h0 W1^T (a1 holds
        the bias and the fixed part of the input's product, W1 the columns of W_1 for h0)."""
        h = h0
        for k, (W, b, out) in enumerate(zip(self.W, self.b, self.h)):
            if k == 0 and a1 is not None:
                if out.shape[0] == 1:
                    torch.addmm(a1[0], h[0], W1[0].t(), out=out[0])
                else:
                    torch.baddbmm(a1, h, W1.transpose(1, 2), out=out)
            else:
                _affine(out, b, h, W)
            if k < len(self.W) - 1:
                out.tanh_() if self.tanh else out.relu_()
            h = out
        return h

    def backward(self, G: torch.Tensor, h0: torch.Tensor | None, W1: torch.Tensor | None = None,
                 out: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> None:
        """From G = dL/dh_L (N, R, out): the layer gradients into ``gW``/``gb`` when ``h0``, the
        forward pass's input, is given (None: a frozen network, none computed); with ``W1``
        (columns of W_1) and ``out`` given, also dL/dh_0 = G_1 W1 into ``out``. With ``rows``
        (indices into the forward pass's rows), G and h0 hold only those rows: the others have
        dL/dh_L = 0 and add nothing to any sum, so they are left out."""
        hidden, dhs = self.h[:-1], self.G
        if rows is not None:
            hidden = [h[:, rows] for h in hidden]
            dhs = [torch.empty_like(h) for h in hidden]
        for k in range(len(self.W) - 1, -1, -1):
            if h0 is not None:
                h_in = hidden[k - 1] if k > 0 else h0
                if h_in.shape[-1] < 8:  # (h_in^T G)^T: far faster than G^T h_in for a narrow input
                    self.gW[k].copy_(torch.bmm(h_in.transpose(1, 2), G).transpose(1, 2))
                else:
                    _mm(self.gW[k], G.transpose(1, 2), h_in)
                torch.sum(G, dim=1, out=self.gb[k])
            if k > 0:
                dh = dhs[k - 1]
                if G.shape[-1] == 1:  # a one-column G: G W_k is an outer product, elementwise the same
                    torch.mul(G, self.W[k], out=dh)
                else:
                    _mm(dh, G, self.W[k])
                if self.tanh:
                    _aten.tanh_backward.grad_input(dh, hidden[k - 1], grad_input=dh)
                else:
                    _aten.threshold_backward.grad_input(dh, hidden[k - 1], 0, grad_input=dh)
                G = dh
        if out is not None:
            _mm(out, G, W1)


# ---- loss heads: dL/d(network outputs), the derivatives of train/losses.py's losses ------------
def grad_V(V_x: torch.Tensor, V_next: torch.Tensor, V_0: torch.Tensor, dt: float, s) -> tuple[torch.Tensor, ...]:
    """(dL_V/dV_x, dL_V/dV_next, dL_V/dV_0) of ``losses.loss_V`` (form ``s.v_loss``), M samples:
    with Vd = (V_next - V_x)/dt and [.] the indicator (ReLU's derivative, 0 at 0):
      paper:  dV_x = -[V_x < 0]/M - [Vd > 0]/(M dt),     dV_next = [Vd > 0]/(M dt),      dV_0 = 2 V_0
      margin: dV_x = -wneg [V_x < 0]/M - [Vd + m > 0]/(M dt), dV_next = [Vd + m > 0]/(M dt), dV_0 = 2 w0 V_0
      rate:   r = [Vd + rate V_x > 0]/M,  dV_x = -wneg [V_x < 0]/M + r (rate - 1/dt),  dV_next = r/dt."""
    M = V_x.shape[-1]
    Vd = losses.vdot(V_x, V_next, dt)
    neg = (V_x < 0).to(V_x.dtype) / M
    if s.v_loss == "paper":
        r, wneg, w0 = (Vd > 0).to(V_x.dtype) / M, 1.0, 1.0
    elif s.v_loss == "margin":
        r, wneg, w0 = (Vd + s.v_margin > 0).to(V_x.dtype) / M, s.v_wneg, s.v_w0
    elif s.v_loss == "rate":
        r, wneg, w0 = (Vd + s.v_rate * V_x > 0).to(V_x.dtype) / M, s.v_wneg, s.v_w0
    else:
        raise ValueError(f"unknown V loss {s.v_loss!r} (paper | margin | rate)")
    g_next = r / dt
    g_x = -wneg * neg - g_next
    if s.v_loss == "rate":
        g_x = g_x + s.v_rate * r
    return g_x, g_next, 2.0 * w0 * V_0


def grad_D(D_xa: torch.Tensor, target: torch.Tensor, D_0: torch.Tensor, inv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(dL_D/dD(x_i, a_i), dL_D/dD(0, 0)) of ``losses.loss_D``, inv = 1/(|z_i|^2 + lam):
    2 (D_i - Vdot_i) inv_i^2 / M and 2 D(0, 0)."""
    return 2.0 * (D_xa - target) * (inv * inv) / D_xa.shape[-1], 2.0 * D_0


def grad_pi_D(D: torch.Tensor, inv: torch.Tensor, form: str) -> torch.Tensor:
    """dL_pi/dD(x_i, pi(x_i)) of ``losses.loss_pi``, P samples, inv = 1/(|z_i|^2 + lam'):
    paper: (inv_i + [D_i > 0]) / P;  sharp: 10 [D_i = max D]/#max + 50/P + 100 [D_i > 0]."""
    pos = (D > 0).to(D.dtype)
    if form == "paper":
        return (inv + pos) / D.shape[-1]
    if form == "sharp":
        top = (D == D.amax(-1, keepdim=True)).to(D.dtype)
        return 10.0 * top / top.sum(-1, keepdim=True) + 50.0 / D.shape[-1] + 100.0 * pos
    raise ValueError(f"unknown policy loss {form!r} (paper | sharp)")


# ---- the three phases ------------------------------------------------------------------------
class VStep:
    """L_V and dL_V/dtheta_V on x_V = [x_1..x_M, x_1'..x_M', 0] (N, 2M + 1, n_x).

    pd: V = |phi(z) - phi(0)|^2 + eps |z|^2, so dL/dphi(z_i) = 2 g_i (phi(z_i) - phi(0)) and
    dL/dphi(0) = -sum_i 2 g_i (phi(z_i) - phi(0)) with g = dL/dV; plain: V = phi(z), dL/dphi = g.
    L_V's ReLUs make g_i = 0 wherever the decrease condition holds with its margin (most states
    once V is trained); when fewer than ``sparse_below`` of the rows (any task) have g_i != 0, the
    backward pass runs on those rows only (and phi(0)'s): the same sums without their zero terms."""

    def __init__(self, module: nn.Module, params: dict, buffers: dict, x_V: torch.Tensor, M: int, dt: float, s,
                 sparse_below: float = 0.5):
        self.M, self.dt, self.s, self.pd = M, dt, s, module.form == "pd"
        self.sparse_below = sparse_below
        self.z = x_V.to(params["phi.0.weight"].dtype) * buffers["inv_scale"][:, None, :]
        self.mlp = _MLP(module.phi, "phi.", params, self.z.shape[1])
        self.ez2 = module.eps * (self.z * self.z).sum(-1)
        self.d = torch.empty_like(self.mlp.h[-1])
        self.names = list(params)

    def values(self) -> torch.Tensor:
        """V on the rows of x_V, (N, 2M + 1); for pd, self.d holds phi(z) - phi(0)."""
        o = self.mlp.forward(self.z)
        if not self.pd:
            return o[..., 0]
        torch.sub(o, o[:, -1:], out=self.d)
        return (self.d * self.d).sum(-1) + self.ez2

    def __call__(self, want_loss: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        M, s = self.M, self.s
        V = self.values()
        V_x, V_next, V_0 = V[:, :M], V[:, M : 2 * M], V[:, -1]
        g = torch.empty_like(V)
        g[:, :M], g[:, M : 2 * M], g[:, -1] = grad_V(V_x, V_next, V_0, self.dt, s)
        active = (g != 0).any(0)
        active[-1] = True  # phi(0)'s row: -sum_i of the others (pd)
        rows = None
        if int(active.sum()) < self.sparse_below * g.shape[1]:
            rows = active.nonzero().squeeze(1)
            g, d, z = g[:, rows], self.d[:, rows], self.z[:, rows]
        else:
            d, z = self.d, self.z
        if self.pd:
            G = d.mul_(2.0 * g[..., None])
            G[:, -1] -= G.sum(1)
        else:
            G = g[..., None]
        self.mlp.backward(G, z, rows=rows)
        if self.pd:  # phi's output bias cancels in phi(z) - phi(0): its gradient is 0, not rounding noise
            self.mlp.gb[-1].zero_()
        loss = losses.loss_V(V_x, V_next, V_0, self.dt, s.v_loss, s.v_margin, s.v_w0, s.v_wneg, s.v_rate) if want_loss else None
        grads = self.mlp.grads()
        return loss, [grads[n] for n in self.names]


def _d_input(buffers: dict, x: torch.Tensor, a: torch.Tensor, dtype: torch.dtype):
    """D's inputs z = x / x_scale and w = (a - u_center) / u_scale."""
    z = x.to(dtype) * buffers["inv_x_scale"][:, None, :]
    w = (a.to(dtype) - buffers["u_center"][:, None, :]) * buffers["inv_u_scale"][:, None, :]
    return z, w


class DStep:
    """L_D and dL_D/dpsi on x_D = [x_1..x_M, 0], a_D = [a_1..a_M, u_trim] with Vdot_i fixed.
    generic: D = h([z, w]); affine: D = h_0(z) + h_1(z) . w, so dL/dh_0 = g, dL/dh_1 = g w."""

    def __init__(self, module: nn.Module, params: dict, buffers: dict, x_D, a_D, target, z2, lam: float):
        dtype = params["net.0.weight"].dtype
        self.generic = module.form == "generic"
        z, self.w = _d_input(buffers, x_D, a_D, dtype)
        self.inp = torch.cat([z, self.w], -1) if self.generic else z
        self.mlp = _MLP(module.net, "net.", params, z.shape[1])
        self.target, self.z2, self.lam = target.to(dtype), z2.to(dtype), lam
        self.inv = 1.0 / (self.z2 + lam)
        self.names = list(params)

    def __call__(self, want_loss: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        h = self.mlp.forward(self.inp)
        D = h[..., 0] if self.generic else h[..., 0] + (h[..., 1:] * self.w).sum(-1)
        g_xa, g_0 = grad_D(D[:, :-1], self.target, D[:, -1], self.inv)
        g = torch.cat([g_xa, g_0[:, None]], 1)[..., None]
        G = g if self.generic else torch.cat([g, g * self.w], -1)
        self.mlp.backward(G, self.inp)
        loss = losses.loss_D(D[:, :-1], self.target, D[:, -1], self.z2, self.lam) if want_loss else None
        grads = self.mlp.grads()
        return loss, [grads[n] for n in self.names]


class PiStep:
    """The policy loss (``losses.policy_objective``: L_pi + effort + proximal terms) and its gradient
    in phi, D frozen, on the states x_pi (N, P, n_x).

    u = clamp(r, u_low, u_high), r = u_trim + u_scale (g(z) - g(0)), w = (u - u_center)/u_scale:
    dL/dr = [u_low <= r <= u_high] dL/du, dL/dg(z_i) = u_scale dL/dr_i, dL/dg(0) = -sum_i of it;
    dL/du = dL/dD dD/dw / u_scale + the effort and proximal terms' derivatives."""

    def __init__(self, pi: nn.Module, D: nn.Module, params: dict, bufs: dict, D_params: dict, x_pi: torch.Tensor,
                 z2: torch.Tensor, u0: torch.Tensor, u_before: torch.Tensor, u_scale: torch.Tensor, s):
        dtype = params["g.0.weight"].dtype
        bp, bd = bufs["pi"], bufs["D"]
        self.s, self.P = s, x_pi.shape[1]
        x = x_pi.to(dtype)
        z = torch.cat([x * bp["inv_scale"][:, None, :], torch.zeros_like(x[:, :1])], 1)  # last row: g(0)
        self.z = z
        self.g = _MLP(pi.g, "g.", params, z.shape[1])
        self.u_trim, self.u_scale = bp["u_trim"][:, None, :], bp["u_scale"][:, None, :]
        self.u_low, self.u_high = bp["u_low"][:, None, :], bp["u_high"][:, None, :]
        self.u_center, self.inv_u_scale = bd["u_center"][:, None, :], bd["inv_u_scale"][:, None, :]
        self.z2, self.inv = z2.to(dtype), 1.0 / (z2.to(dtype) + s.lam_pi)
        self.u0, self.u_before, self.fam_u_scale = u0.to(dtype), u_before.to(dtype), u_scale.to(dtype)
        frozen = {k: v.detach() for k, v in D_params.items()}
        self.generic = D.form == "generic"
        self.Dmlp = _MLP(D.net, "net.", frozen, self.P)
        zD = x * bd["inv_x_scale"][:, None, :]
        n_x = zD.shape[-1]
        if self.generic:  # a_1 = [z, w] W_1^T + b_1 = (z W_z^T + b_1) + w W_w^T
            W1 = frozen["net.0.weight"]
            self.a1 = torch.baddbmm(frozen["net.0.bias"].unsqueeze(1), zD, W1[:, :, :n_x].transpose(1, 2))
            self.W1w = W1[:, :, n_x:]
            self.gw = torch.empty(x.shape[0], self.P, self.W1w.shape[-1], dtype=dtype)
        else:
            self.h = self.Dmlp.forward(zD).clone()  # h(z), fixed: D and x do not change
        self.names = list(params)

    def _u(self) -> tuple[torch.Tensor, torch.Tensor]:
        o = self.g.forward(self.z)
        r = self.u_trim + self.u_scale * (o[:, :-1] - o[:, -1:])
        return r, torch.clamp(r, self.u_low, self.u_high)

    def _D(self, w: torch.Tensor) -> torch.Tensor:
        if self.generic:
            return self.Dmlp.forward(w, self.a1, self.W1w)[..., 0]
        return self.h[..., 0] + (self.h[..., 1:] * w).sum(-1)

    def __call__(self, want_loss: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        s = self.s
        r, u = self._u()
        w = (u - self.u_center) * self.inv_u_scale
        D = self._D(w)
        gD = grad_pi_D(D, self.inv, s.pi_loss)
        if self.generic:
            self.Dmlp.backward(gD[..., None], None, self.W1w, self.gw)
            gw = self.gw
        else:
            gw = gD[..., None] * self.h[..., 1:]
        gu = gw * self.inv_u_scale
        if s.pi_effort > 0:  # mu mean_i |w_e|^2 inv_i, w_e = (u - u0)/u_scale
            gu = gu + (2.0 * s.pi_effort / self.P) * ((u - self.u0) / self.fam_u_scale) * self.inv[..., None] / self.fam_u_scale
        if s.pi_prox > 0:  # prox mean_i |(u - u_before)/u_scale|^2
            gu = gu + (2.0 * s.pi_prox / self.P) * (u - self.u_before) / (self.fam_u_scale * self.fam_u_scale)
        gr = gu * ((r >= self.u_low) & (r <= self.u_high)).to(gu.dtype) * self.u_scale
        G = torch.cat([gr, -gr.sum(1, keepdim=True)], 1)
        self.g.backward(G, self.z)
        self.g.gb[-1].zero_()  # g's output bias cancels in g(z) - g(0)
        loss = losses.policy_objective(D, u, self.u_before, self.u0, self.z2, s, self.fam_u_scale) if want_loss else None
        grads = self.g.grads()
        return loss, [grads[n] for n in self.names]
