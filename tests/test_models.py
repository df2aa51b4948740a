from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from av_clpf.core.ensemble import binary_entropy, member_weights
from av_clpf.core.metrics import confusion, mean_ci95, weighted_auc
from av_clpf.core.models import Adam, BatchedMLP, intervention_loss, ordering_loss


def test_intervention_loss_is_weighted_bce():
    logits = torch.tensor([[0.3, -1.2, 2.0]])
    n1 = torch.tensor([[2.0, 0.0, 1.0]])
    n0 = torch.tensor([[1.0, 3.0, 0.0]])
    expected = (
        2 * F.binary_cross_entropy_with_logits(logits[0, 0], torch.tensor(1.0))
        + 1 * F.binary_cross_entropy_with_logits(logits[0, 0], torch.tensor(0.0))
        + 3 * F.binary_cross_entropy_with_logits(logits[0, 1], torch.tensor(0.0))
        + 1 * F.binary_cross_entropy_with_logits(logits[0, 2], torch.tensor(1.0))
    ) / 7
    log_p1, log_p0 = F.logsigmoid(logits), F.logsigmoid(-logits)
    torch.testing.assert_close(intervention_loss(log_p1, log_p0, n1, n0)[0], expected)


def test_ordering_loss_prefers_more_violations_after_interventions():
    n1 = torch.tensor([[1.0, 0.0]])
    n0 = torch.tensor([[0.0, 1.0]])
    good = ordering_loss(torch.tensor([[2.0, 0.0]]), n1, n0, "softplus")
    bad = ordering_loss(torch.tensor([[0.0, 2.0]]), n1, n0, "softplus")
    torch.testing.assert_close(good, F.softplus(torch.tensor([-2.0])))  # -log softmax (eq. 12)
    assert good.item() < np.log(2) < bad.item()
    # The default hinge: zero once eq. 11 holds, the shortfall otherwise.
    assert ordering_loss(torch.tensor([[2.0, 0.0]]), n1, n0).item() == 0.0
    assert ordering_loss(torch.tensor([[0.0, 2.0]]), n1, n0).item() == 2.0
    # No intervened visit: J_1 undefined, no ordering pressure.
    assert ordering_loss(torch.tensor([[1.0, 2.0]]), torch.zeros(1, 2), torch.ones(1, 2)).item() == 0.0


def test_batched_mlp_members_are_independent():
    gen = torch.Generator().manual_seed(0)
    m = BatchedMLP(3, 4, (8,), gen)
    x = torch.randn(5, 4, generator=gen)
    out = m(x)
    assert out.shape == (3, 5)
    assert not torch.allclose(out[0], out[1])
    out[1].sum().backward()
    assert m.weights[0].grad[0].abs().sum() == 0 and m.weights[0].grad[1].abs().sum() > 0


def test_batched_mlp_training_pass_equals_autograd_and_refuses_a_stale_backward():
    """_TrainPass's written-out backward gives autograd's floats (values and every gradient, with
    two hidden layers, one and none), and a backward after a later pass overwrote its buffers is
    an error, not a gradient of the wrong activations."""
    from av_clpf.core.models import _logits

    gen = torch.Generator().manual_seed(1)
    x = torch.randn(37, 5, generator=gen)
    for hidden in ((16, 8), (8,), ()):
        m = BatchedMLP(4, 5, hidden, gen)
        params = [*m.weights, *m.biases]
        upstream = torch.randn(4, 37, generator=gen)
        expected = _logits(x, m.weights, m.biases)  # plain autograd
        grads = torch.autograd.grad((expected * upstream).sum(), params)
        out = m(x)
        assert out.grad_fn is not None and "TrainPass" in type(out.grad_fn).__name__
        assert torch.equal(out, expected)
        layered = x.unsqueeze(0).expand(4, -1, -1)  # the plain formula, layer by layer
        for i, (w, b) in enumerate(zip(m.weights, m.biases, strict=True)):
            layered = torch.baddbmm(b, layered, w)
            layered = F.relu(layered) if i < len(hidden) else layered
        torch.testing.assert_close(out, layered.squeeze(-1), rtol=1e-6, atol=1e-6)
        for got, want in zip(torch.autograd.grad((out * upstream).sum(), params), grads, strict=True):
            assert torch.equal(got, want)
    m = BatchedMLP(2, 5, (8,), gen)
    stale = m(x).sum()
    m(x)  # a second training pass reuses the workspace
    with pytest.raises(RuntimeError, match="another training pass"):
        stale.backward()


def test_member_weights_eq15():
    n1 = np.array([1.0, 0.0, 0.0, 1.0])
    n0 = np.array([0.0, 1.0, 1.0, 0.0])
    good = np.array([0.45, 0.05, 0.05, 0.45])  # right ranking, never above 1/2
    bad = np.array([0.2, 0.3, 0.3, 0.2])
    probs = np.stack([good, bad])
    w_acc = member_weights(probs, n1, n0, "accuracy", 0.01)
    np.testing.assert_allclose(w_acc, [0.5, 0.5])  # the literal eq. 15 cannot tell them apart
    w_lik = member_weights(probs, n1, n0, "likelihood", 0.05)
    assert abs(w_lik.sum() - 1) < 1e-12 and w_lik[0] > 0.95
    np.testing.assert_allclose(member_weights(probs, n1, n0, "uniform", 1.0), [0.5, 0.5])


def test_metrics():
    m = confusion(np.array([1, 1, 0, 0], bool), np.array([1, 0, 1, 0], bool))
    assert m["acc"] == 0.5 and m["precision"] == 0.5 and m["recall"] == 0.5 and m["acc_none"] == 0.5
    assert weighted_auc(np.array([0.9, 0.1]), np.array([1.0, 0.0]), np.array([0.0, 1.0])) == 1.0
    assert weighted_auc(np.array([0.5, 0.5]), np.array([1.0, 0.0]), np.array([0.0, 1.0])) == 0.5
    mean, half = mean_ci95(np.array([1.0, 2.0, 3.0]))
    assert mean == 2.0 and abs(half - 1.96 * 1.0 / np.sqrt(3)) < 1e-3
    np.testing.assert_allclose(binary_entropy(np.array([0.5, 1.0])), [1.0, 0.0], atol=1e-9)


def test_adam_matches_torch_optim_adam():
    """Our Adam (no torch._dynamo import) takes torch.optim.Adam's steps, on a loss with curvature,
    through betas other than the defaults, and leaves a parameter without a gradient alone."""
    g = torch.Generator().manual_seed(0)
    shapes = [(3, 4), (4,), (2, 3, 5), (2,)]
    start = [torch.randn(shape, generator=g) for shape in shapes]
    targets = [torch.randn(shape, generator=g) for shape in shapes[:-1]]  # the last one gets no grad
    for lr, betas in ((0.01, (0.9, 0.999)), (0.1, (0.5, 0.9))):
        ours_p = [p.clone().requires_grad_() for p in start]
        ref_p = [p.clone().requires_grad_() for p in start]
        ours = Adam(ours_p, lr=lr, betas=betas)
        ref = torch.optim.Adam(ref_p, lr=lr, betas=betas)
        for _ in range(25):
            for params, opt in ((ours_p, ours), (ref_p, ref)):
                opt.zero_grad()
                loss = sum(
                    ((p - t) ** 4).sum() + torch.sin(3 * p).sum()
                    for p, t in zip(params[:-1], targets, strict=True)
                )
                loss.backward()
                opt.step()
            for a, b in zip(ours_p, ref_p, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        assert not torch.equal(ours_p[0], start[0]), "the parameters moved"
        assert torch.equal(ours_p[-1], start[-1]) and torch.equal(ref_p[-1], start[-1])


def test_an_intervention_pulls_a_near_zero_constraint_model_back_up():
    """Issue 18's collapse: after an epoch without interventions C-hat is ~1e-15 everywhere, so
    f-hat of a later intervened visit is ~1e-15 too; its gradient must not vanish there."""
    from av_clpf.core.models import log_intervention, log_no_intervention

    logits = torch.tensor([[-34.0, -30.0]], requires_grad=True)  # C-hat ~ 1e-15, 1e-13
    w = torch.tensor([1.0, 0.5])  # one row: the visited pair and a pair ahead of it
    log_p0 = log_no_intervention(torch.sigmoid(logits), w, torch.tensor([1.0]), torch.tensor([0, 0]), 1)
    log_p1 = log_intervention(log_p0)
    assert float(log_p1.detach()) < -29.0  # f-hat ~ 1e-13, finite
    log_p1.sum().backward()
    # d log f-hat / d logit_u is u's share of f-hat ~ sum_u C-hat_u (1 - exp(-W_u)) (scale-free)
    share = torch.exp(logits.detach()) * -torch.expm1(-w)
    torch.testing.assert_close(logits.grad, share / share.sum(), atol=1e-4, rtol=0)
    assert torch.isfinite(log_intervention(torch.tensor([0.0])))  # log 0 is still guarded


def test_heldout_likelihood_and_fit_diagnostic():
    from av_clpf.core.metrics import fit_diagnostic, heldout_likelihood

    n1, n0 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 2.0, 1.0])
    # earlier D: 1 intervention in 8 visits -> base rate (1 + 1) / (8 + 2) = 0.2
    good = heldout_likelihood(np.array([0.8, 0.1, 0.1]), n1, n0, 1.0, 8.0)
    expected = (np.log(0.8) + 3 * np.log(0.9)) / 4 - (np.log(0.2) + 3 * np.log(0.8)) / 4
    assert good["heldout_gain"] == pytest.approx(expected) and good["heldout_foreseen"] == 1.0
    stuck = heldout_likelihood(np.array([1e-12, 1e-12, 1e-12]), n1, n0, 1.0, 8.0)
    assert stuck["heldout_gain"] < 0 and stuck["heldout_foreseen"] == 0.0
    assert np.isnan(heldout_likelihood(np.zeros(1), np.zeros(1), np.ones(1), 0.0, 0.0)["heldout_foreseen"])
    # pooled over the second half of the epochs, weighted by visits and interventions
    epochs = [{"epoch": 1}, {"epoch": 2, **stuck}, {"epoch": 3, **good}, {"epoch": 4, **good}]
    diag = fit_diagnostic(epochs)
    assert diag["supported"] and diag["heldout_foreseen"] == 1.0
    assert diag["heldout_gain"] == pytest.approx(expected)
    assert not fit_diagnostic([{"epoch": 1}, {"epoch": 2, **stuck}])["supported"]
    assert not fit_diagnostic([{"epoch": 1}])["supported"]
    # the share of flagged feature rows no feedback reached is reported beside the held-out scores
    reported = fit_diagnostic([*epochs[:-1], {**epochs[-1], "c_unsupported": 0.45}])
    assert reported["unsupported"] == 0.45 and reported["supported"]
    assert np.isnan(diag["unsupported"])  # not recorded (an older run)
