"""The model and its free energy against independent computations (closed forms, MC, FD)."""

from __future__ import annotations

import math

import pytest
import torch

from brain.errors import DataError, ModelConfigError
from brain.model import (
    PVRNN,
    LayerConfig,
    PVRNNConfig,
    draw_eps,
    free_energy,
    init_A,
    kl_diag_gauss,
)

SMALL = PVRNNConfig(layers=(LayerConfig(3, 2, 2.0, 0.3, 0.7), LayerConfig(2, 1, 3.0, 0.9)), n_x=4)


def _setup(config=SMALL, B=2, T=5, seed=0, dtype=torch.float64):
    torch.manual_seed(seed)
    model = PVRNN(config).to(dtype)
    g = torch.Generator().manual_seed(seed)
    A_mu = [0.5 * torch.randn(B, T, lc.z, generator=g, dtype=dtype) for lc in config.layers]
    A_ls = [0.3 * torch.randn(B, T, lc.z, generator=g, dtype=dtype) for lc in config.layers]
    eps = draw_eps(config, B, T, g, dtype)
    X = torch.randn(B, T, config.n_x, generator=g, dtype=dtype)
    return model, X, A_mu, A_ls, eps


def test_kl_closed_form_matches_monte_carlo():
    g = torch.Generator().manual_seed(1)
    mu_q, ls_q = torch.tensor([0.3, -0.5], dtype=torch.float64), torch.tensor([-0.2, 0.4])
    mu_p, ls_p = torch.tensor([-0.1, 0.2], dtype=torch.float64), torch.tensor([0.1, -0.3])
    ls_q, ls_p = ls_q.double(), ls_p.double()
    n = 400_000
    z = mu_q + ls_q.exp() * torch.randn(n, 2, generator=g, dtype=torch.float64)

    def logpdf(x, mu, ls):
        return -0.5 * ((x - mu) / ls.exp()) ** 2 - ls - 0.5 * math.log(2 * math.pi)

    sample = logpdf(z, mu_q, ls_q) - logpdf(z, mu_p, ls_p)  # (n, 2): log q - log p
    mc, se = sample.mean(0), sample.std(0) / math.sqrt(n)
    closed = kl_diag_gauss(mu_q, ls_q, mu_p, ls_p)
    assert torch.all((closed - mc).abs() < 4 * se + 1e-4), (closed, mc, se)
    assert torch.all(closed > 0)
    # KL of a distribution to itself is zero
    assert torch.allclose(
        kl_diag_gauss(mu_q, ls_q, mu_q, ls_q), torch.zeros(2, dtype=torch.float64)
    )


def test_free_energy_gradient_matches_finite_differences():
    model, X, A_mu, A_ls, eps = _setup()
    leaves = [*A_mu, *A_ls]
    for a in leaves:
        a.requires_grad_(True)
    mask = torch.tensor([True, False, True, True])

    def F():
        return free_energy(model, X, A_mu, A_ls, eps, mask=mask)[0]

    F().backward()
    named = [(f"A{i}", a) for i, a in enumerate(leaves)] + list(model.named_parameters())
    g = torch.Generator().manual_seed(3)
    checked = 0
    for name, p in named:
        flat = p.data.view(-1)
        grad = p.grad.view(-1)
        for j in torch.randperm(flat.numel(), generator=g)[:4].tolist():
            old = flat[j].item()
            h = 1e-6
            with torch.no_grad():
                flat[j] = old + h
                fp = F().item()
                flat[j] = old - h
                fm = F().item()
                flat[j] = old
            fd = (fp - fm) / (2 * h)
            assert abs(fd - grad[j].item()) <= 1e-6 * max(1.0, abs(fd)), (name, j, fd, grad[j])
            checked += 1
    assert checked > 40


def test_free_energy_matches_equations_written_out():
    """One step-by-step recomputation of F straight from docs/pvrnn.md, independent of forward()."""
    model, X, A_mu, A_ls, eps = _setup(B=1, T=3)
    F, parts = free_energy(model, X, A_mu, A_ls, eps)
    L = model.layers
    h = [torch.zeros(1, lc.d, dtype=torch.float64) for lc in SMALL.layers]
    d = [torch.zeros_like(x) for x in h]
    total = 0.0
    for t in range(3):
        z, kl_t = [], 0.0
        for l, lc in enumerate(SMALL.layers):
            if t == 0:
                mp, lp = torch.zeros(1, lc.z).double(), torch.zeros(1, lc.z).double()
            else:
                mp = torch.tanh(d[l] @ L[l].prior_mu.weight.T + L[l].prior_mu.bias)
                lp = d[l] @ L[l].prior_logsigma.weight.T + L[l].prior_logsigma.bias
            mq, sq = torch.tanh(A_mu[l][:, t]), torch.exp(A_ls[l][:, t])
            z.append(mq + sq * eps[l][:, t])
            sp = lp.exp()
            kl = torch.log(sp / sq) + (sq**2 + (mq - mp) ** 2) / (2 * sp**2) - 0.5
            kl_t += (lc.w1 if t == 0 else lc.w) / lc.z * kl.sum()
        pre0 = L[0].W_dd(d[0]) + L[0].W_zd(z[0]) + d[1] @ L[0].W_down.weight.T
        pre1 = L[1].W_dd(d[1]) + L[1].W_zd(z[1]) + d[0] @ L[1].W_up.weight.T
        h = [(1 - 1 / 2.0) * h[0] + pre0 / 2.0, (1 - 1 / 3.0) * h[1] + pre1 / 3.0]
        d = [torch.tanh(x) for x in h]
        Xt = model.W_out(d[0])
        total += ((X[:, t] - Xt) ** 2).sum() / SMALL.n_x + kl_t
    assert torch.allclose(F, total, rtol=1e-12, atol=1e-12)
    assert torch.allclose(F, parts["rec"] + sum(parts["kl"]), rtol=1e-12)


def test_mask_uses_only_observed_dims_and_divides_by_their_number():
    model, X, A_mu, A_ls, eps = _setup(B=1, T=4)
    mask = torch.tensor([False, True, False, True])
    X_nan = X.clone()
    X_nan[..., ~mask] = float("nan")  # unobserved values must never be read
    _, parts = free_energy(model, X_nan, A_mu, A_ls, eps, mask=mask)
    out = parts["out"]
    expect = ((X[..., mask] - out.X[..., mask]) ** 2).sum() / 2
    assert torch.isfinite(parts["rec"]) and torch.allclose(parts["rec"], expect)
    full = torch.ones(1, 4, 4, dtype=torch.bool)
    full[0, 2] = False  # a per-step mask: step 2 unobserved contributes nothing
    _, p2 = free_energy(model, X, A_mu, A_ls, eps, mask=full)
    keep = [0, 1, 3]
    assert torch.allclose(p2["rec"], ((X - out.X)[:, keep] ** 2).sum() / 4)


@pytest.mark.parametrize(
    "mask, words",
    [
        (torch.ones(3, dtype=torch.bool), r"shape \(3,\) does not fit"),
        (torch.ones(1, 2, 4, dtype=torch.bool), "does not fit"),
        (torch.ones(4), "must be bool"),
    ],
)
def test_mask_that_does_not_fit_is_refused(mask, words):
    model, X, A_mu, A_ls, eps = _setup(B=1, T=4)
    with pytest.raises(DataError, match=words):
        free_energy(model, X, A_mu, A_ls, eps, mask=mask)


def test_prior_first_flag_selects_unit_prior_and_w1():
    model, X, A_mu, A_ls, eps = _setup(B=1, T=2)
    h0, d0 = model.zero_state(1)
    d0 = [x + 0.5 for x in d0]  # a carried, non-zero state
    out_carried = model(A_mu, A_ls, eps, d0=d0, h0=h0, prior_first=False)
    out_fresh = model(A_mu, A_ls, eps, d0=d0, h0=h0, prior_first=True)
    for l in range(2):
        assert torch.all(out_fresh.mu_p[l][:, 0] == 0) and torch.all(
            out_fresh.sigma_p[l][:, 0] == 1
        )
        mp, _ = model.layers[l].prior(d0[l])
        assert torch.allclose(out_carried.mu_p[l][:, 0], mp)
    # with identical priors the two F differ only by w1 vs w at step 0
    z_model, X2, A2, S2, e2 = _setup(B=1, T=1)
    Ff, pf = free_energy(z_model, X2, A2, S2, e2, prior_first=True)
    h0, d0 = z_model.zero_state(1)
    for layer in z_model.layers:  # zero prior weights: the carried prior is N(0, I) too
        for lin in (layer.prior_mu, layer.prior_logsigma):
            torch.nn.init.zeros_(lin.weight)
            torch.nn.init.zeros_(lin.bias)
    Fc, pc = free_energy(z_model, X2, A2, S2, e2, d0=d0, h0=h0, prior_first=False)
    for l, lc in enumerate(SMALL.layers):
        assert torch.allclose(pf["kl"][l] / lc.w1, pc["kl"][l] / lc.w)


def test_prior_rollout_and_zero_noise_follow_the_prior_mean():
    model, *_ = _setup()
    A_mu, A_ls = init_A(SMALL, 1, 6, torch.float64)
    eps = [torch.zeros_like(a) for a in A_mu]
    gen = model.prior_rollout(eps, prior_first=True)
    for l in range(2):
        assert torch.allclose(gen.z[l], gen.mu_p[l])
        assert torch.allclose(gen.z[l][:, 0], torch.zeros(1, SMALL.layers[l].z).double())


@pytest.mark.parametrize(
    "layer, words",
    [
        (LayerConfig(0, 1, 2.0, 0.1), "d and z"),
        (LayerConfig(4, 1, 0.5, 0.1), "tau"),
        (LayerConfig(4, 1, 2.0, -1.0), "meta-priors"),
    ],
)
def test_bad_config_is_refused(layer, words):
    with pytest.raises(ModelConfigError, match=words):
        PVRNNConfig(layers=(layer,))


def test_paper_config_and_weight_names():
    cfg = PVRNNConfig.paper(0.005)
    assert [(lc.d, lc.z, lc.tau) for lc in cfg.layers] == [(40, 4, 2), (20, 2, 4), (10, 1, 8)]
    assert [lc.w for lc in cfg.layers] == pytest.approx([0.005, 0.05, 0.5])
    assert PVRNNConfig.from_dict(cfg.to_dict()) == cfg
    names = {n for n, _ in PVRNN(cfg).named_parameters()}
    assert "layers.0.W_down.weight" in names and "layers.0.W_up.weight" not in names
    assert "layers.2.W_up.weight" in names and "layers.2.W_down.weight" not in names
    assert {"W_out.weight", "W_out.bias", "layers.1.W_dd.bias", "layers.1.prior_mu.bias"} <= names
    assert "layers.1.W_zd.bias" not in names
