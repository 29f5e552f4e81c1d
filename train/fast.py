"""Fused D-learning steps: the losses of V, D and pi and their parameter gradients from
hand-written forward and backward passes of the small MLPs, in buffers allocated once per phase,
without autograd (``DLearningSettings.kernels = "fused"``; :func:`train.dlearning.iteration`).

An MLP with layers k = 1..L, h_0 its input, act = tanh or ReLU:
  forward   a_k = h_{k-1} W_k^T + b_k,   h_k = act(a_k) (k < L),   h_L = a_L
  backward  G_L = dL/da_L,   dL/dW_k = G_k^T h_{k-1},   dL/db_k = sum_i G_k,
            G_{k-1} = (G_k W_k) * act'(a_{k-1}),   tanh' = 1 - h^2,   ReLU' = [h > 0],
            dL/dh_0 = G_1 W_1   (pi's step backpropagates through D to its action input).
A trained network's input h_0 is fixed for a phase, so its first layer is one product with the
bias folded in: a_1 = [h_0, 1] [W_1, b_1]^T, and [dL/dW_1, dL/db_1] = G_1^T [h_0, 1].
Per phase, what does not change between its Adam steps is computed once: the scaled inputs
z = x / x_scale, eps |z|^2 of V, D's inputs and 2 / (M (|z|^2 + lam)^2); in the pi phase D is
frozen and x fixed, so D's first layer on the state, z W_z^T + b_1, is one product (affine D: all
of h(z)). phi(0) and g(0) are the batch's last row (a zero state appended) instead of a separate
pass; the loss heads' derivatives are written out below beside the loss they differentiate
(train/losses.py); V's backward pass skips the rows where L_V's ReLUs give dL/dV = 0 (:class:`VStep`).
The gradients go into caller-given tensors (views of the flat gradient that :class:`FlatAdam`
steps with: :func:`train.dlearning._adam_steps_fused`).

The computation equals the autograd path's up to float rounding (different summation orders,
1/(|z|^2 + lam) multiplied instead of divided, the bias in the first layer's product), except that
phi's and g's output bias, which cancels in phi(z) - phi(0) and g(z) - g(0), is left out of the
forward pass and its gradient is its exact value 0 (autograd's is rounding noise, which Adam turns
into steps of about lr on a weight without effect).
tests/train/test_fast.py compares losses and gradients with autograd's in float64 and short float32
iterations; benchmarks/dlearning_kernels_outcomes.py compares training outcomes over seeds.
Shapes: a leading task dimension N on everything; inside :class:`_MLP`, N = 1 runs 2-D
``addmm``/``mm``/``mv`` on the task's views, N > 1 ``baddbmm``/``bmm``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from train import losses

_aten = torch.ops.aten


def _affine(out: torch.Tensor, b: torch.Tensor, h: torch.Tensor, Wt: torch.Tensor) -> None:
    """out = h W^T + b, Wt = W^T: one task (2-D, b (o,)) or N tasks (3-D, b (N, 1, o))."""
    if h.dim() == 2:
        torch.addmm(b, h, Wt, out=out)
    else:
        torch.baddbmm(b, h, Wt, out=out)


def _mm(out: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """out = a @ b (2-D) or per task (3-D)."""
    if a.dim() == 2:
        torch.mm(a, b, out=out)
    else:
        torch.bmm(a, b, out=out)


def _take(src: torch.Tensor, rows: torch.Tensor, buf: torch.Tensor) -> torch.Tensor:
    """src[..., rows, :] (rows along the second-to-last dimension) written into the front of the
    flat buffer ``buf``, shaped (..., len(rows), width)."""
    shape = src.shape[:-2] + (rows.numel(), src.shape[-1])
    return torch.index_select(src, src.dim() - 2, rows, out=buf[: math.prod(shape)].view(shape))


class _MLP:
    """The Linear layers of one ``nn.Sequential`` MLP bound to stacked parameters (weights
    (N, out, in), biases (N, out), the tensors Adam updates in place), with activation and
    gradient buffers for a fixed number of rows R.

    ``grads`` (name -> tensor shaped like the parameter) receives the gradients (None: zeros
    allocated here). ``inp`` (N, R, in), if given, is the phase's fixed input; with ``fold_bias``
    the first layer is then one product [inp, 1] [W_1, b_1]^T, forward and backward (fewer passes
    over the rows; for few rows the separate bias costs fewer operations). ``out_bias=False``: the output
    bias b_L is left out of h_L (it cancels in the caller's loss) and its gradient stays 0."""

    def __init__(self, seq: nn.Sequential, prefix: str, params: dict[str, torch.Tensor], rows: int,
                 grads: dict[str, torch.Tensor] | None = None, inp: torch.Tensor | None = None, out_bias: bool = True,
                 fold_bias: bool = True):
        names = [n for n, m in seq.named_children() if isinstance(m, nn.Linear)]
        acts = {type(m) for m in seq if not isinstance(m, nn.Linear)}
        if acts - {nn.Tanh, nn.ReLU} or len(acts) > 1 or len(names) * 2 - 1 != len(seq):
            raise ValueError(f"fused kernels take Linear/Tanh or Linear/ReLU stacks, got {seq}")
        self.tanh = acts == {nn.Tanh}
        self.keys = [(f"{prefix}{n}.weight", f"{prefix}{n}.bias") for n in names]
        self.out_bias = out_bias
        if grads is None:
            grads = {k: torch.zeros_like(params[k].detach()) for pair in self.keys for k in pair}
        self.gW_N = [grads[w] for w, _ in self.keys]
        self.gb_N = [grads[b] for _, b in self.keys]
        # detached views of the leaves: Adam's in-place updates show, no autograd graph is built
        W = [params[w].detach() for w, _ in self.keys]
        b = [params[b].detach() for _, b in self.keys]
        N, dt = W[0].shape[0], W[0].dtype
        task = (lambda t: t[0]) if N == 1 else (lambda t: t)  # one task: its 2-D views (mm, not bmm)
        self.task = task
        self.W = [task(w) for w in W]  # (out, in) or (N, out, in)
        self.Wt = [w.transpose(-1, -2) for w in self.W]
        self.b = [task(v) for v in b]  # (out,) or (N, out)
        self.b_rows = [v if N == 1 else v.unsqueeze(-2) for v in self.b]  # broadcast over rows
        self.gW, self.gb = [task(g) for g in self.gW_N], [task(g) for g in self.gb_N]
        if not out_bias:
            self.gb[-1].zero_()
        self.h_N = [torch.empty(N, rows, w.shape[1], dtype=dt) for w in W]  # h_1 .. h_L (h_L = output)
        self.h = [task(h) for h in self.h_N]
        # flat buffers for the rows of a sparse backward pass (gathered h_k, G_k): (.., rows, width) views
        self.h_rows = [torch.empty(h.numel(), dtype=dt) for h in self.h_N[:-1]]
        self.G_buf = [torch.empty(h.numel(), dtype=dt) for h in self.h_N[:-1]]
        self.x1 = self.x0 = None
        if inp is not None and not fold_bias:  # h_0 itself, and dL/dW_1^T = h_0^T G_1 (fast for a narrow h_0)
            self.x0 = task(inp.to(dt)).contiguous()
            self.x0_rows = torch.empty(self.x0.numel(), dtype=dt)
            self.gW1t = torch.empty_like(self.W[0].transpose(-1, -2), memory_format=torch.contiguous_format)
        elif inp is not None:
            self.x1 = task(torch.cat([inp.to(dt), torch.ones_like(inp[..., :1], dtype=dt)], -1))  # [h_0, 1]
            self.x1_rows = torch.empty(self.x1.numel(), dtype=dt)
            self.Wb1 = torch.empty(self.W[0].shape[:-1] + (self.W[0].shape[-1] + 1,), dtype=dt)  # [W_1, b_1]
            *tasks, o, i = self.Wb1.shape
            self.gWb1 = torch.empty(*tasks, i, o, dtype=dt)  # its gradient, transposed: [h_0, 1]^T G_1
            self.Wb1_W, self.Wb1_b, self.Wb1_t = self.Wb1[..., :-1], self.Wb1[..., -1], self.Wb1.transpose(-1, -2)
            self.gWb1_W, self.gWb1_b = self.gWb1[..., :-1, :].transpose(-1, -2), self.gWb1[..., -1, :]

    def grads(self) -> dict[str, torch.Tensor]:
        return {k: g for (kw, kb), gW, gb in zip(self.keys, self.gW_N, self.gb_N) for k, g in ((kw, gW), (kb, gb))}

    def forward(self, h0: torch.Tensor | None = None, a1: torch.Tensor | None = None, W1: torch.Tensor | None = None) -> torch.Tensor:
        """h_L (N, R, out) for the fixed input (``h0`` None) or for ``h0`` (N, R, in); with ``a1`` and
        ``W1`` given, a_1 = a1 + h0 W1^T (a1 holds the bias and the fixed part of the input's product,
        W1 the columns of W_1 for h0)."""
        L = len(self.W)
        h = None if h0 is None else self.task(h0)
        for k in range(L):
            out = self.h[k]
            if k == 0 and h0 is None and self.x0 is not None:
                _affine(out, self.b_rows[0], self.x0, self.Wt[0])
            elif k == 0 and h0 is None:  # a_1 = [h_0, 1] [W_1, b_1]^T
                self.Wb1_W.copy_(self.W[0])
                self.Wb1_b.copy_(self.b[0])
                _mm(out, self.x1, self.Wb1_t)
            elif k == 0 and a1 is not None:
                _affine(out, self.task(a1), h, self.task(W1).transpose(-1, -2))
            elif k == L - 1 and out.shape[-1] == 1 and out.dim() == 2:  # one output: a matrix-vector product
                if self.out_bias:
                    torch.addmv(self.b[k], h, self.W[k][0], out=out[:, 0])
                else:
                    torch.mv(h, self.W[k][0], out=out[:, 0])
            elif k == L - 1 and not self.out_bias:
                _mm(out, h, self.Wt[k])
            else:
                _affine(out, self.b_rows[k], h, self.Wt[k])
            if k < L - 1:
                out.tanh_() if self.tanh else out.relu_()
            h = out
        return self.h_N[-1]

    def backward(self, G: torch.Tensor, grads: bool = True, W1: torch.Tensor | None = None,
                 out: torch.Tensor | None = None, rows: torch.Tensor | None = None) -> None:
        """From G = dL/dh_L (N, R, out): the layer gradients into the gradient tensors when ``grads``
        (the fixed input's network; False: a frozen network, none computed); with ``W1`` (columns of
        W_1) and ``out`` given, also dL/dh_0 = G_1 W1 into ``out``. With ``rows`` (sorted indices into
        the forward pass's rows), G holds only those rows: the others have dL/dh_L = 0 and add nothing
        to any sum, so they are left out."""
        G = self.task(G)
        hidden, x1, x0 = self.h[:-1], self.x1, self.x0
        if rows is not None:
            hidden = [_take(h, rows, buf) for h, buf in zip(hidden, self.h_rows)]
            x1 = None if x1 is None else _take(x1, rows, self.x1_rows)
            x0 = None if x0 is None else _take(x0, rows, self.x0_rows)
        for k in range(len(self.W) - 1, -1, -1):
            if grads and k == 0 and x0 is not None:
                _mm(self.gW1t, x0.transpose(-1, -2), G)
                self.gW[0].copy_(self.gW1t.transpose(-1, -2))
                torch.sum(G, dim=-2, out=self.gb[0])
            elif grads and k == 0:  # [dL/dW_1, dL/db_1]^T = [h_0, 1]^T G_1
                _mm(self.gWb1, x1.transpose(-1, -2), G)
                self.gW[0].copy_(self.gWb1_W)
                self.gb[0].copy_(self.gWb1_b)
            elif grads:
                h_in = hidden[k - 1]
                if G.shape[-1] == 1 and G.dim() == 2:  # one output: dL/dW_L = h^T g, a matrix-vector product
                    torch.mv(h_in.t(), G[:, 0], out=self.gW[k][0])
                else:
                    _mm(self.gW[k], G.transpose(-1, -2), h_in)
                if k < len(self.W) - 1 or self.out_bias:
                    torch.sum(G, dim=-2, out=self.gb[k])
            if k > 0:
                h = hidden[k - 1]
                dh = self.G_buf[k - 1][: h.numel()].view(h.shape)
                if G.shape[-1] == 1:  # a one-column G: G W_k is an outer product, elementwise the same
                    torch.mul(G, self.W[k], out=dh)
                else:
                    _mm(dh, G, self.W[k])
                if self.tanh:
                    _aten.tanh_backward.grad_input(dh, h, grad_input=dh)
                else:
                    _aten.threshold_backward.grad_input(dh, h, 0, grad_input=dh)
                G = dh
        if out is not None:
            _mm(self.task(out), G, self.task(W1))


class FlatAdam:
    """``torch.optim.Adam``'s default step (betas 0.9, 0.999, eps 1e-8) on one flat parameter
    tensor, in place and without temporaries: m = lerp(m, g, 1 - beta1), v = beta2 v + (1 - beta2) g^2,
    theta -= lr / (1 - beta1^t) m / (sqrt(v) / sqrt(1 - beta2^t) + eps), the operations of
    :class:`train.dlearning.Adam` in the same order."""

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.param, self.lr, self.eps = param, lr, eps
        self.beta1, self.beta2 = betas
        self.exp_avg, self.exp_avg_sq, self.denom = (torch.zeros_like(param) for _ in range(3))
        self.t = 0

    @torch.no_grad()
    def step(self, grad: torch.Tensor) -> None:
        self.t += 1
        self.exp_avg.lerp_(grad, 1 - self.beta1)
        self.exp_avg_sq.mul_(self.beta2).addcmul_(grad, grad, value=1 - self.beta2)
        torch.sqrt(self.exp_avg_sq, out=self.denom)
        self.denom.div_((1 - self.beta2**self.t) ** 0.5).add_(self.eps)
        self.param.addcdiv_(self.exp_avg, self.denom, value=-self.lr / (1 - self.beta1**self.t))


# ---- loss heads: dL/d(network outputs), the derivatives of train/losses.py's losses ------------
class VLossGrad:
    """(dL_V/dV_x, dL_V/dV_next, dL_V/dV_0) of ``losses.loss_V`` (form ``s.v_loss``), M samples:
    with Vd = (V_next - V_x)/dt and [.] the indicator (ReLU's derivative, 0 at 0):
      paper:  dV_x = -[V_x < 0]/M - [Vd > 0]/(M dt),     dV_next = [Vd > 0]/(M dt),      dV_0 = 2 V_0
      margin: dV_x = -wneg [V_x < 0]/M - [Vd + m > 0]/(M dt), dV_next = [Vd + m > 0]/(M dt), dV_0 = 2 w0 V_0
      rate:   r = [Vd + rate V_x > 0]/M,  dV_x = -wneg [V_x < 0]/M + r (rate - 1/dt),  dV_next = r/dt.
    The factors 1/M, 1/(M dt), -wneg/M, rate/M are tensors of the values' dtype made once (the same
    roundings as dividing the indicators by M, then by dt); [Vd + m > 0] is evaluated as [Vd > -m],
    the same indicator (a rounded sum of two floats is 0 only where the exact one is). ``nonneg``:
    V >= 0 by construction (pd), so [V_x < 0] = 0 and dV_x = -dV_next (rate: + rate r)."""

    def __init__(self, M: int, dt: float, s, dtype: torch.dtype, nonneg: bool = False):
        if s.v_loss not in ("paper", "margin", "rate"):
            raise ValueError(f"unknown V loss {s.v_loss!r} (paper | margin | rate)")
        self.M, self.dt, self.form, self.nonneg = M, dt, s.v_loss, nonneg
        self.margin, self.rate = s.v_margin, s.v_rate
        wneg, w0 = (1.0, 1.0) if s.v_loss == "paper" else (s.v_wneg, s.v_w0)
        inv_M = torch.ones((), dtype=dtype) / M
        self.c_next, self.c_neg, self.c_rate, self.c_0 = inv_M / dt, inv_M * -wneg, inv_M * s.v_rate, 2.0 * w0

    def __call__(self, V_x: torch.Tensor, V_next: torch.Tensor, V_0: torch.Tensor,
                 out: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """The three derivatives; ``out`` (N, 2M + 1), if given, receives them as [dV_x, dV_next, dV_0]
        (V_0 of shape (N,))."""
        M = self.M
        Vd = losses.vdot(V_x, V_next, self.dt)
        if self.form == "paper":
            r = Vd > 0
        elif self.form == "margin":
            r = Vd > -self.margin
        else:
            r = Vd + self.rate * V_x > 0
        g_x, g_next, g_0 = (None, None, None) if out is None else (out[..., :M], out[..., M : 2 * M], out[..., -1])
        g_next = torch.mul(r, self.c_next, out=g_next)
        if self.nonneg:
            g_x = torch.neg(g_next, out=g_x)
        else:
            g_x = torch.mul(V_x < 0, self.c_neg, out=g_x).sub_(g_next)
        if self.form == "rate":
            g_x.add_(torch.mul(r, self.c_rate))
        return g_x, g_next, torch.mul(V_0, self.c_0, out=g_0)


def grad_V(V_x: torch.Tensor, V_next: torch.Tensor, V_0: torch.Tensor, dt: float, s) -> tuple[torch.Tensor, ...]:
    """(dL_V/dV_x, dL_V/dV_next, dL_V/dV_0) of ``losses.loss_V``: :class:`VLossGrad` for these values."""
    return VLossGrad(V_x.shape[-1], dt, s, V_x.dtype)(V_x, V_next, V_0)


def grad_D(D_xa: torch.Tensor, target: torch.Tensor, D_0: torch.Tensor, c: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """[dL_D/dD(x_i, a_i), dL_D/dD(0, 0)] of ``losses.loss_D`` into ``out`` (N, M + 1), with
    c_i = 2 / (M (|z_i|^2 + lam)^2) precomputed: c_i (D_i - Vdot_i) and 2 D(0, 0)."""
    torch.sub(D_xa, target, out=out[..., :-1]).mul_(c)
    torch.mul(D_0, 2.0, out=out[..., -1])
    return out


def grad_pi_D(D: torch.Tensor, inv: torch.Tensor, form: str, out: torch.Tensor | None = None) -> torch.Tensor:
    """dL_pi/dD(x_i, pi(x_i)) of ``losses.loss_pi``, P samples, inv = 1/(|z_i|^2 + lam'):
    paper: (inv_i + [D_i > 0]) / P (into ``out`` when given);  sharp: 10 [D_i = max D]/#max + 50/P + 100 [D_i > 0]."""
    if form == "paper":
        return torch.add(inv, D > 0, out=out).div_(D.shape[-1])
    pos = (D > 0).to(D.dtype)
    if form == "sharp":
        top = (D == D.amax(-1, keepdim=True)).to(D.dtype)
        return 10.0 * top / top.sum(-1, keepdim=True) + 50.0 / D.shape[-1] + 100.0 * pos
    raise ValueError(f"unknown policy loss {form!r} (paper | sharp)")


def _ordered(mlp: _MLP, names: list[str]) -> list[torch.Tensor]:
    """The network's gradient tensors in the order of ``names`` (the parameters' order)."""
    grads = mlp.grads()
    return [grads[n] for n in names]


# ---- the three phases ------------------------------------------------------------------------
class VStep:
    """L_V and dL_V/dtheta_V on x_V = [x_1..x_M, x_1'..x_M', 0] (N, 2M + 1, n_x).

    pd: V = |phi(z) - phi(0)|^2 + eps |z|^2, so dL/dphi(z_i) = 2 g_i (phi(z_i) - phi(0)) and
    dL/dphi(0) = -sum_i 2 g_i (phi(z_i) - phi(0)) with g = dL/dV; plain: V = phi(z), dL/dphi = g.
    L_V's ReLUs make g_i = 0 wherever the decrease condition holds with its margin (most states
    once V is trained); when fewer than ``sparse_below`` of the rows (any task) have g_i != 0, the
    backward pass runs on those rows only (and phi(0)'s): the same sums without their zero terms.
    ``grads``, if given, receives the gradients (else tensors allocated here)."""

    def __init__(self, module: nn.Module, params: dict, buffers: dict, x_V: torch.Tensor, M: int, dt: float, s,
                 sparse_below: float = 0.5, grads: dict | None = None):
        self.M, self.dt, self.s, self.pd = M, dt, s, module.form == "pd"
        self.sparse_below = sparse_below
        self.z = x_V.to(params["phi.0.weight"].dtype) * buffers["inv_scale"][:, None, :]
        self.mlp = _MLP(module.phi, "phi.", params, self.z.shape[1], grads, inp=self.z, out_bias=not self.pd)
        self.ez2 = module.eps * (self.z * self.z).sum(-1)
        out = self.mlp.h_N[-1]
        self.d, self.dd = torch.empty_like(out), torch.empty_like(out)
        self.V, self.g = torch.empty_like(out[..., 0]), torch.empty_like(out[..., 0])
        self.ones = torch.ones(out.shape[-1], dtype=out.dtype)
        self.d_rows, self.g_rows = torch.empty(out.numel(), dtype=out.dtype), torch.empty(out.shape[0] * out.shape[1], dtype=out.dtype)
        self.grad = VLossGrad(M, dt, s, out.dtype, nonneg=self.pd)
        self.V_x, self.V_next, self.V_0 = self.V[:, :M], self.V[:, M : 2 * M], self.V[:, -1]
        self.active = torch.empty(out.shape[1], dtype=torch.bool)
        self.grads = _ordered(self.mlp, list(params))

    def values(self) -> torch.Tensor:
        """V on the rows of x_V, (N, 2M + 1); for pd, self.d holds phi(z) - phi(0) (phi's output
        bias left out: it cancels) and V = (d * d) 1 + eps |z|^2."""
        o = self.mlp.forward()
        if not self.pd:
            self.V.copy_(o[..., 0])
            return self.V
        torch.sub(o, o[:, -1:], out=self.d)
        torch.mul(self.d, self.d, out=self.dd)
        if o.shape[0] == 1:
            torch.addmv(self.ez2[0], self.dd[0], self.ones, out=self.V[0])
        else:
            torch.sum(self.dd, -1, out=self.V).add_(self.ez2)
        return self.V

    def __call__(self, want_loss: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        s, g = self.s, self.g
        self.values()
        self.grad(self.V_x, self.V_next, self.V_0, out=g)
        if g.shape[0] == 1:
            torch.ne(g[0], 0, out=self.active)
        else:
            torch.any(g != 0, 0, out=self.active)
        self.active[-1:].fill_(True)  # phi(0)'s row: -sum_i of the others (pd)
        rows = self.active.nonzero().view(-1)
        if rows.numel() >= self.sparse_below * g.shape[1]:
            rows = None
        if self.pd:  # G = 2 g d, its last row (phi(0)'s, d = 0 there) -sum of the others
            g.mul_(2.0)
            d, gs = (self.d, g[..., None]) if rows is None else (_take(self.d, rows, self.d_rows), _take(g[..., None], rows, self.g_rows))
            G = d.mul_(gs)
            G[:, -1] -= G.sum(1)
        else:
            G = g[..., None] if rows is None else _take(g[..., None], rows, self.g_rows)
        self.mlp.backward(G, rows=rows)
        loss = losses.loss_V(self.V_x, self.V_next, self.V_0, self.dt, s.v_loss, s.v_margin, s.v_w0, s.v_wneg, s.v_rate) if want_loss else None
        return loss, self.grads


def _d_input(buffers: dict, x: torch.Tensor, a: torch.Tensor, dtype: torch.dtype):
    """D's inputs z = x / x_scale and w = (a - u_center) / u_scale."""
    z = x.to(dtype) * buffers["inv_x_scale"][:, None, :]
    w = (a.to(dtype) - buffers["u_center"][:, None, :]) * buffers["inv_u_scale"][:, None, :]
    return z, w


class DStep:
    """L_D and dL_D/dpsi on x_D = [x_1..x_M, 0], a_D = [a_1..a_M, u_trim] with Vdot_i fixed.
    generic: D = h([z, w]); affine: D = h_0(z) + h_1(z) . w, so dL/dh_0 = g, dL/dh_1 = g w.
    ``grads``, if given, receives the gradients (else tensors allocated here)."""

    def __init__(self, module: nn.Module, params: dict, buffers: dict, x_D, a_D, target, z2, lam: float,
                 grads: dict | None = None):
        dtype = params["net.0.weight"].dtype
        self.generic = module.form == "generic"
        z, self.w = _d_input(buffers, x_D, a_D, dtype)
        inp = torch.cat([z, self.w], -1) if self.generic else z
        self.mlp = _MLP(module.net, "net.", params, z.shape[1], grads, inp=inp)
        self.target, self.z2, self.lam = target.to(dtype), z2.to(dtype), lam
        inv = 1.0 / (self.z2 + lam)
        self.c = 2.0 * (inv * inv) / self.target.shape[-1]
        self.g = torch.empty(z.shape[:2], dtype=dtype)
        self.grads = _ordered(self.mlp, list(params))

    def __call__(self, want_loss: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        h = self.mlp.forward()
        D = h[..., 0] if self.generic else h[..., 0] + (h[..., 1:] * self.w).sum(-1)
        g = grad_D(D[:, :-1], self.target, D[:, -1], self.c, self.g)[..., None]
        G = g if self.generic else torch.cat([g, g * self.w], -1)
        self.mlp.backward(G)
        loss = losses.loss_D(D[:, :-1], self.target, D[:, -1], self.z2, self.lam) if want_loss else None
        return loss, self.grads


class PiStep:
    """The policy loss (``losses.policy_objective``: L_pi + effort + proximal terms) and its gradient
    in phi, D frozen, on the states x_pi (N, P, n_x).

    u = clamp(r, u_low, u_high), r = u_trim + u_scale (g(z) - g(0)), w = (u - u_center)/u_scale:
    dL/dr = [u_low <= r <= u_high] dL/du, dL/dg(z_i) = u_scale dL/dr_i, dL/dg(0) = -sum_i of it;
    dL/du = dL/dD dD/dw / u_scale + the effort and proximal terms' derivatives.
    ``grads``, if given, receives the gradients (else tensors allocated here)."""

    def __init__(self, pi: nn.Module, D: nn.Module, params: dict, bufs: dict, D_params: dict, x_pi: torch.Tensor,
                 z2: torch.Tensor, u0: torch.Tensor, u_before: torch.Tensor, u_scale: torch.Tensor, s,
                 grads: dict | None = None):
        dtype = params["g.0.weight"].dtype
        bp, bd = bufs["pi"], bufs["D"]
        self.s, self.P = s, x_pi.shape[1]
        x = x_pi.to(dtype)
        z = torch.cat([x * bp["inv_scale"][:, None, :], torch.zeros_like(x[:, :1])], 1)  # last row: g(0)
        self.z = z
        self.g = _MLP(pi.g, "g.", params, z.shape[1], grads, inp=z, out_bias=False, fold_bias=False)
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
        N, n_u = x.shape[0], self.u_trim.shape[-1]
        self.r, self.u, self.w = (torch.empty(N, self.P, n_u, dtype=dtype) for _ in range(3))
        self.G = torch.empty(N, self.P + 1, n_u, dtype=dtype)  # dL/dg on the rows of z
        self.gD = torch.empty(N, self.P, dtype=dtype)
        o = self.g.h_N[-1]
        self.o_x, self.o_0 = o[:, :-1], o[:, -1:]
        self.G_x, self.G_0 = self.G[:, :-1], self.G[:, -1:]
        self.grads = _ordered(self.g, list(params))

    def _D(self, w: torch.Tensor) -> torch.Tensor:
        if self.generic:
            return self.Dmlp.forward(w, self.a1, self.W1w)[..., 0]
        return self.h[..., 0] + (self.h[..., 1:] * w).sum(-1)

    def __call__(self, want_loss: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
        s = self.s
        self.g.forward()  # g(z) without its output bias, which cancels in g(z) - g(0)
        r = torch.sub(self.o_x, self.o_0, out=self.r).mul_(self.u_scale).add_(self.u_trim)
        u = torch.clamp(r, self.u_low, self.u_high, out=self.u)
        w = torch.sub(u, self.u_center, out=self.w).mul_(self.inv_u_scale)
        D = self._D(w)
        gD = grad_pi_D(D, self.inv, s.pi_loss, out=self.gD)
        if self.generic:
            self.Dmlp.backward(gD[..., None], False, self.W1w, self.gw)
            gw = self.gw
        else:
            gw = gD[..., None] * self.h[..., 1:]
        gu = gw * self.inv_u_scale
        if s.pi_effort > 0:  # mu mean_i |w_e|^2 inv_i, w_e = (u - u0)/u_scale
            gu = gu + (2.0 * s.pi_effort / self.P) * ((u - self.u0) / self.fam_u_scale) * self.inv[..., None] / self.fam_u_scale
        if s.pi_prox > 0:  # prox mean_i |(u - u_before)/u_scale|^2
            gu = gu + (2.0 * s.pi_prox / self.P) * (u - self.u_before) / (self.fam_u_scale * self.fam_u_scale)
        # dL/dg(z_i) = u_scale [u_low <= r_i <= u_high] dL/du_i ([.] = [clamp(r_i) = r_i]), dL/dg(0) = -sum_i
        torch.mul(gu, u == r, out=self.G_x).mul_(self.u_scale)
        torch.sum(self.G_x, 1, keepdim=True, out=self.G_0).neg_()
        self.g.backward(self.G)
        loss = losses.policy_objective(D, u, self.u_before, self.u0, self.z2, s, self.fam_u_scale) if want_loss else None
        return loss, self.grads
