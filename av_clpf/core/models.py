"""The constraint model C_theta1 (eq. 7), the intervention model I_theta2 (eq. 9) and their
losses L_f (eq. 10) and the ordering term for eq. 11 (eqs. 11-14), batched over the K members.

C_theta1 is a small feed-forward ReLU network (Section V-A), one per member: each layer holds
the K members' weights as one [K, in, out] tensor so that the whole ensemble trains in one pass.
I_theta2 is by default one learned temperature beta_k per member (:class:`ExponentialLink`, the
human's link of eq. 4); the paper's free ReLU network of CV (eq. 9 as written) is a
:class:`BatchedMLP` with ``LearnerConfig.likelihood = "paper"``.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.autograd.function import once_differentiable
from torch.nn import functional as F


class BatchedMLP(nn.Module):
    """K independent ReLU MLPs evaluated together; output is one logit per input.

    The output layer (one unit) is a product of its weights' row [K, 1, d] with the inputs'
    transpose: the same logits as ``baddbmm(b, x, w)`` up to float rounding, in a tenth of the
    time (a GEMM of width 1 is MKL's slowest shape: 2.3 ms against 0.3-0.6 ms for K = 12,
    M = 4,494, d = 32). A training pass on one input shared by all members (the constraint model
    on D's phi rows) is :class:`_TrainPass`: the same floats as autograd's, its activations in
    buffers kept across Adam steps.
    """

    def __init__(
        self, members: int, in_dim: int, hidden: tuple[int, ...], generator: torch.Generator
    ) -> None:
        super().__init__()
        dims = (in_dim, *hidden, 1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default initialization
            w = (torch.rand(members, d_in, d_out, generator=generator) * 2 - 1) * bound
            b = (torch.rand(members, 1, d_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self._workspace = _Workspace()

    @property
    def members(self) -> int:
        return int(self.weights[0].shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [M, in] shared by all members or [K, M, in] per member -> logits [K, M]."""
        params = (*self.weights, *self.biases)
        if x.dim() == 2 and not x.requires_grad and torch.is_grad_enabled():
            return _TrainPass.apply(x, self._workspace, *params)
        return _logits(x, self.weights, self.biases)

    def release(self) -> None:
        """Free the training pass's buffers (a fit's end; the next training pass makes new ones)."""
        self._workspace = _Workspace()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_workspace"] = _Workspace()  # buffers are scratch, never part of a copy
        return state


def _logits(x, weights, biases, hidden_out=None) -> torch.Tensor:
    """The members' logits [K, M] (autograd-traceable), the hidden activations into
    ``hidden_out`` when given (:class:`_TrainPass`)."""
    if x.dim() == 2:
        x = x.unsqueeze(0).expand(weights[0].shape[0], -1, -1)
    for i, (w, b) in enumerate(zip(weights[:-1], biases[:-1], strict=True)):
        if hidden_out is None:
            x = F.relu(torch.baddbmm(b, x, w))
        else:
            x = torch.baddbmm(b, x, w, out=hidden_out[i]).relu_()
    w, b = weights[-1], biases[-1]
    return torch.baddbmm(b.transpose(1, 2), w.transpose(1, 2), x.transpose(1, 2)).squeeze(1)


class _Workspace:
    """The hidden activations and their gradients of a training pass, [K, M, d] each, reused
    while the shape stays (a fit's Adam steps on one D): no allocation, and so no page faults,
    per step. ``generation`` counts training passes, so that a backward whose activations a later
    pass has overwritten is refused instead of computed from the wrong numbers."""

    def __init__(self) -> None:
        self.shape: tuple = ()
        self.generation = 0

    def buffers(self, members: int, like: torch.Tensor, hidden: tuple[int, ...]) -> None:
        """Buffers for ``members`` x the rows of ``like`` (its dtype and device) x each hidden width."""
        shape = (members, like.shape[0], hidden, like.dtype, like.device)
        if self.shape != shape:
            self.shape = shape
            new = [like.new_empty(members, like.shape[0], d) for d in hidden * 2]
            self.hidden, self.grads = new[: len(hidden)], new[len(hidden) :]
        self.generation += 1


class _TrainPass(torch.autograd.Function):
    """:func:`_logits` on one input shared by the members, with the backward written out: the
    same products autograd would take (``bmm`` of the transposed factors, the ReLU's mask by
    ``threshold_backward``, the biases' sums over rows), in place in the workspace."""

    @staticmethod
    def forward(ctx, x, work, *params):  # noqa: D102
        n = len(params) // 2
        weights, biases = params[:n], params[n:]
        work.buffers(weights[0].shape[0], x, tuple(w.shape[2] for w in weights[:-1]))
        ctx.work, ctx.generation = work, work.generation
        ctx.save_for_backward(x, *weights)
        return _logits(x, weights, biases, work.hidden)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):  # noqa: D102
        x, *weights = ctx.saved_tensors
        work = ctx.work
        if work.generation != ctx.generation:
            raise RuntimeError("BatchedMLP: another training pass ran before this one's backward")
        n = len(weights)
        inputs = [x.unsqueeze(0).expand(weights[0].shape[0], -1, -1), *work.hidden]
        g = grad.unsqueeze(1)  # [K, 1, M]: the output layer's gradient, transposed
        grad_w = [None] * n
        grad_b = [None] * n
        grad_w[-1] = torch.bmm(g, inputs[-1]).transpose(1, 2)
        grad_b[-1] = g.sum(dim=2, keepdim=True)
        if n > 1:
            g = torch.mul(g.transpose(1, 2), weights[-1].transpose(1, 2), out=work.grads[-1])
        for i in range(n - 2, -1, -1):
            torch.ops.aten.threshold_backward.grad_input(g, work.hidden[i], 0.0, grad_input=g)
            grad_w[i] = torch.bmm(inputs[i].transpose(1, 2), g)
            grad_b[i] = g.sum(dim=1, keepdim=True)
            if i > 0:
                g = torch.bmm(g, weights[i].transpose(1, 2), out=work.grads[i - 1])
        return (None, None, *grad_w, *grad_b)


class Adam:
    """Plain Adam (Kingma & Ba) over a list of tensors.

    torch.optim's optimizers import torch._dynamo on first use, which costs seconds in
    every worker process; this is the same update rule without that import.
    """

    def __init__(
        self,
        params: list[torch.Tensor],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.t = 0

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1**self.t, 1 - b2**self.t
        for p, m, v in zip(self.params, self.m, self.v, strict=True):
            if p.grad is None:
                continue
            m.mul_(b1).add_(p.grad, alpha=1 - b1)
            v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
            p.addcdiv_(m / c1, (v / c2).sqrt_().add_(self.eps), value=-self.lr)


def intervention_loss(
    log_p1: torch.Tensor, log_p0: torch.Tensor, n1: torch.Tensor, n0: torch.Tensor
) -> torch.Tensor:
    """L_f (eq. 10): the binary cross-entropy of f-hat over D, per member [K], from log f-hat
    and log (1 - f-hat) [K, N] (every likelihood gives both in a stable form).

    Rows carry counts n1 (intervened) and n0 (not) of their repeated visits; the loss is per visit.
    """
    total = (n1 + n0).sum(dim=-1).clamp_min(1e-12)
    return -(n1 * log_p1 + n0 * log_p0).sum(dim=-1) / total


LOG_P0_CEILING = -float(torch.finfo(torch.float32).tiny)
"""The largest log (1 - f-hat) that :func:`log_intervention` accepts: the float32 number closest
to 0 below it, a guard against log 0 only. A guard at -1e-7 (before issue 18) silenced the
gradient of every intervened visit whose f-hat the model put below 1e-7, so a model that had
learned "no constraint anywhere" from an epoch without interventions could not be pulled back by
any later intervention [nats]."""


def log_intervention(log_p0: torch.Tensor) -> torch.Tensor:
    """log f-hat = log(1 - exp(log (1 - f-hat))), stable and with a gradient for every f-hat > 0.

    The gradient of an intervened visit with respect to C-hat is scale-free (for small C-hat,
    log f-hat ~ log sum_p W_p C-hat_p), so intervened visits pull a near-zero C-hat back up as
    strongly as a moderate one.
    """
    return torch.log(-torch.expm1(torch.clamp(log_p0, max=LOG_P0_CEILING)))


def ordering_loss(
    cv: torch.Tensor, n1: torch.Tensor, n0: torch.Tensor, mode: str = "hinge", margin: float = 0.0
) -> torch.Tensor:
    """The ordering constraint of eq. 11, J_1 > J_0, as a loss per member [K].

    J_1 and J_0 are the mean CV^h over intervened and non-intervened visits (eqs. 13, 14).
    ``hinge`` (the default) enforces eq. 11 as a constraint, relu(margin - (J_1 - J_0)): zero
    once it holds. ``softplus`` is eq. 12 as written, L_c = -log softmax over (J_1, J_0) =
    softplus(J_0 - J_1): linear in C-hat and never saturating, so it keeps pushing C-hat up on
    every pair common after interventions. Zero where a member has no intervened visit
    (J_1 undefined).
    """
    w1 = n1.sum(dim=-1)
    w0 = n0.sum(dim=-1)
    j1 = (n1 * cv).sum(dim=-1) / w1.clamp_min(1e-12)
    j0 = (n0 * cv).sum(dim=-1) / w0.clamp_min(1e-12)
    if mode == "softplus":
        loss = F.softplus(j0 - j1)
    elif mode == "hinge":
        loss = F.relu(margin - (j1 - j0))
    else:
        raise ValueError(f"unknown ordering loss {mode!r}")
    return torch.where((w1 > 0) & (w0 > 0), loss, torch.zeros_like(loss))


class ExponentialLink(nn.Module):
    """I_theta2 in the human's link form (eq. 4): f-hat = 1 - exp(-beta_k CV), one beta_k > 0 per
    member -- monotone in CV and 0 when no violation is foreseen, so every visit without an
    intervention pays for the blame its CV puts on the pairs ahead."""

    def __init__(self, members: int, beta_init: float, learn: bool) -> None:
        super().__init__()
        raw = math.log(math.expm1(beta_init))  # softplus^-1
        self.raw_beta = nn.Parameter(torch.full((members,), raw), requires_grad=learn)

    def beta(self) -> torch.Tensor:
        """beta_k [K] (softplus of the raw parameter)."""
        return F.softplus(self.raw_beta)


def no_intervention_terms(c: torch.Tensor, w: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """log(1 - c_p (1 - exp(-beta_k W_jp))) per occupancy triplet and member: the factor of one
    pair ahead in :func:`log_no_intervention`. c [nnz, K] (C-hat of each triplet's pair), w [nnz],
    beta [K] -> [nnz, K]."""
    return torch.log1p(-c * (-torch.expm1(-w[:, None] * beta[None, :])).clamp(max=1.0 - 1e-7))


def log_no_intervention(
    c: torch.Tensor, w: torch.Tensor, beta: torch.Tensor, row: torch.Tensor, rows: int
) -> torch.Tensor:
    """log P(f = 0 | s_j) when each pair's constraint is an unknown Bernoulli(C-hat) (``noisy-or``).

    The human does not intervene w.p. exp(-beta CV) with CV = sum_p W_jp C(p) (eqs. 4, 6). With
    C(p) ~ Bernoulli(c_p) independently, E[exp(-beta sum_p W_jp C(p))] =
    prod_p (1 - c_p (1 - exp(-beta W_jp))). c [K, nnz], w [nnz], beta [K], row [nnz] -> [K, rows].
    (The ensemble computes the same terms for all members at once, with the gradient in closed
    form: ``ensemble._NoisyOr``.)
    """
    terms = no_intervention_terms(c.T, w, beta).T
    out = torch.zeros(c.shape[0], rows)
    return out.index_add(1, row, terms)
