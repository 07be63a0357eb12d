"""The TVAE network: shapes, loss terms against hand computations, KL against Monte Carlo."""

import math

import numpy as np
import pytest
import torch

from tvae.nets.tvae import TrajectoryVAE, TVAEConfig, gaussian_kl


def _net(ci=False, **kw):
    torch.manual_seed(0)
    sizes = {"encoder_hidden": (16,), "decoder_hidden": (16,), "decoder_out_hidden": (16,), **kw}
    return TrajectoryVAE(TVAEConfig(
        n_steps=12, dim=3, dt=0.01, latent_dim=4, conditional_independence=ci,
        loc=(1.0, 2.0, 3.0), scale=(2.0, 1.0, 0.5), **sizes))


def _batch(b=5, t=12):
    torch.manual_seed(1)
    values = torch.randn(b, t, 3)
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[0, 5:] = False
    cut = torch.tensor([3, 0, 6, 11, 2])
    input_mask = mask & (torch.arange(t) < cut[:, None])
    return {"values": values * mask[..., None], "mask": mask,
            "inputs": values * input_mask[..., None], "input_mask": input_mask, "cut": cut}


def test_closed_form_kl_matches_monte_carlo():
    torch.manual_seed(0)
    mu_q, logvar_q = torch.randn(4), torch.randn(4) * 0.5
    mu_p, logvar_p = torch.randn(4), torch.randn(4) * 0.5
    q = torch.distributions.Normal(mu_q, torch.exp(0.5 * logvar_q))
    p = torch.distributions.Normal(mu_p, torch.exp(0.5 * logvar_p))
    z = q.sample((400_000,))
    mc = (q.log_prob(z) - p.log_prob(z)).sum(-1).mean()
    assert float(gaussian_kl(mu_q, logvar_q, mu_p, logvar_p)) == pytest.approx(float(mc), abs=0.02)
    assert float(gaussian_kl(mu_q, logvar_q, mu_q, logvar_q)) == pytest.approx(0.0, abs=1e-6)


def test_gaussian_nll_matches_a_hand_computation():
    net = _net()
    with torch.no_grad():
        net.log_noise.copy_(torch.tensor([0.0, math.log(4.0), math.log(0.25)]))
    y = torch.zeros(1, 12, 3)
    y_hat = torch.zeros(1, 12, 3)
    y_hat[0, 0] = torch.tensor([1.0, 2.0, 0.5])
    mask = torch.zeros(1, 12, dtype=torch.bool)
    mask[0, 0] = True  # only step 0 counts
    by_hand = 0.5 * (1.0 / 1.0 + 4.0 / 4.0 + 0.25 / 0.25) + 0.5 * (
        0 + math.log(4.0) + math.log(0.25)) + 1.5 * math.log(2 * math.pi)
    assert float(net.gaussian_nll(y_hat, y, mask)) == pytest.approx(by_hand, rel=1e-6)


def test_loss_terms_add_up_and_backpropagate():
    net = _net()
    terms = net.loss_terms(_batch())
    assert set(terms) == {"loss", "kl", "nll"}
    assert float(terms["loss"]) == pytest.approx(float(terms["kl"] + terms["nll"]), rel=1e-6)
    assert float(terms["kl"]) >= 0
    terms["loss"].backward()
    assert all(p.grad is not None for p in net.parameters())


def test_kl_vanishes_when_the_past_is_the_whole_window():
    batch = _batch()
    batch["inputs"], batch["input_mask"] = batch["values"], batch["mask"]
    assert float(_net().loss_terms(batch)["kl"]) == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("ci", [False, True])
def test_sample_shapes_units_and_ci_ignores_the_past(ci):
    net = _net(ci).eval()
    batch = _batch()
    out = net.sample(batch["inputs"], batch["input_mask"], 7)
    assert out.shape == (7, 5, 12, 3)
    # the decoder output is de-standardised: a zero network output maps to loc
    for p in net.head[-1].parameters():
        torch.nn.init.zeros_(p)
    out = net.sample(batch["inputs"], batch["input_mask"], 3)
    torch.testing.assert_close(out[0, 0, 0], torch.tensor([1.0, 2.0, 3.0]))
    assert (net.past_net is None) == ci


def test_same_generator_same_samples():
    net = _net().eval()
    b = _batch()
    s1 = net.sample(b["inputs"], b["input_mask"], 4, torch.Generator().manual_seed(5))
    s2 = net.sample(b["inputs"], b["input_mask"], 4, torch.Generator().manual_seed(5))
    torch.testing.assert_close(s1, s2)


@pytest.mark.parametrize("ci", [False, True])
def test_with_a_generator_a_trajectorys_samples_do_not_depend_on_the_batch(ci):
    """The Forecaster protocol's common random numbers (validation metrics rely on them): the
    same trajectory twice in a batch gets the same samples, equal to its samples alone."""
    net = _net(ci).eval()
    b = _batch()
    values, mask = b["inputs"][[2, 0, 2]], b["input_mask"][[2, 0, 2]]
    batch = net.sample(values, mask, 6, torch.Generator().manual_seed(3))
    alone = net.sample(values[:1], mask[:1], 6, torch.Generator().manual_seed(3))
    torch.testing.assert_close(batch[:, 0], batch[:, 2], rtol=0, atol=0)
    torch.testing.assert_close(batch[:, :1], alone, rtol=1e-5, atol=1e-6)
    unseeded = net.sample(values, mask, 6)  # without one, every trajectory draws its own
    assert not torch.allclose(unseeded[:, 0], unseeded[:, 2])


def test_noise_var_is_in_data_units():
    net = _net()
    torch.testing.assert_close(net.noise_var, torch.tensor([4.0, 1.0, 0.25]))


@pytest.mark.parametrize("ci", [False, True])
def test_ci_decoder_ignores_the_past_and_the_full_one_does_not(ci):
    """Same latent z, two different pasts: equal outputs for TVAE CI only."""
    net = _net(ci).eval()
    batch = _batch()
    other = torch.randn_like(batch["inputs"]) * batch["input_mask"][..., None]
    z = torch.randn(2, 5, 4)
    with torch.no_grad():
        a = net.decode(z, net.past_features(batch["inputs"], batch["input_mask"]))
        b = net.decode(z, net.past_features(other, batch["input_mask"]))
    if ci:
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    else:
        assert (a - b).abs().max() > 1e-3


@pytest.mark.parametrize("sizes", [
    {}, {"ci": True}, {"encoder_hidden": (16, 8), "decoder_hidden": (8,)},
    {"decoder_out_hidden": (16, 8)}, {"ci": True, "decoder_out_hidden": (16, 8, 8)},
])
def test_sampler_equals_the_networks_own_functions(sizes):
    """The prediction path (fused first layers, cached layouts, observed span only) is the
    same function as encode/decode, to float32 rounding, for every variant and depth."""
    ci = sizes.pop("ci", False)
    net = _net(ci, **sizes).eval()
    b = _batch()
    eps = torch.randn(7, 5, 4)
    with torch.no_grad():
        want = net.decode_draws(b["inputs"], b["input_mask"], eps)  # plain module calls
        got = net.sampler().sample_steps(b["inputs"], b["input_mask"], eps)
    assert got.shape == (7, 5, 12, 3)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("steps", [[0, 1, 2, 3], [2, 3, 5, 6, 7], [0, 11], [4]])
def test_decoding_some_steps_equals_those_rows_of_the_full_grid(steps):
    net = _net().eval()
    b = _batch()
    eps, steps = torch.randn(3, 5, 4), np.array(steps)
    sampler = net.sampler()
    with torch.no_grad():
        full = sampler.sample_steps(b["inputs"], b["input_mask"], eps)  # (S, B, T, D)
        some = sampler.sample_steps(b["inputs"], b["input_mask"], eps, steps)
    torch.testing.assert_close(some, full[:, :, steps], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("steps", [None, [2, 3, 4, 5, 6, 7], [0, 11]])
def test_output_layer_over_live_units_only_is_the_same_function(steps):
    """With most of the output layer's inputs dead in every sample, the sampler multiplies only
    the live ones (whole grid, a block of steps, scattered steps): same samples as the plain
    module calls, to float32 rounding."""
    net = _net().eval()
    with torch.no_grad():
        net.z_in.bias[:12] = -1e3  # 12 of the 16 units below the output layer never fire
    b, eps = _batch(), torch.randn(7, 5, 4)
    with torch.no_grad():
        want = net.decode_draws(b["inputs"], b["input_mask"], eps)
        got = net.sampler().sample_steps(b["inputs"], b["input_mask"], eps,
                                         None if steps is None else np.array(steps))
    torch.testing.assert_close(got, want if steps is None else want[:, :, steps],
                               rtol=1e-5, atol=1e-5)


def test_dead_units_are_left_out_of_the_product_and_nan_units_are_not():
    """Observable through the weights: rows of dead units may hold anything (here NaN) without
    reaching the output, while a NaN input unit is live and reaches it."""
    from tvae.nets.tvae_sampler import LIVE_FRACTION, _addmm_live

    torch.manual_seed(0)
    h, w, bias = torch.randn(30, 64).relu(), torch.randn(64, 9), torch.randn(9)
    h[:, :40] = 0.0  # 24 of 64 live
    w[:40] = float("nan")
    got = _addmm_live(bias, h, w)
    torch.testing.assert_close(got, torch.addmm(bias, h[:, 40:], w[40:]))
    h[3, 50] = float("nan")
    assert _addmm_live(bias, h, w)[3].isnan().all() and _addmm_live(bias, h, w)[4].isfinite().all()
    assert torch.equal(_addmm_live(bias, torch.zeros(30, 64), w), bias.expand(30, -1))
    h[:, :int(LIVE_FRACTION * 64) + 1] = 1.0  # mostly live: the plain product
    assert _addmm_live(bias, h, w).isnan().all()


def test_first_layers_over_the_observed_span_and_step_by_step_equal_the_dense_sum():
    net = _net().eval()
    b = _batch()
    values, mask = b["inputs"][2:3], b["input_mask"][2:3]  # steps 0..5 observed
    sampler = net.sampler()
    with torch.no_grad():
        dense = torch.cat([net.encoder[0](net._flat_input(values, mask)),
                           net.past_net[0](net._flat_input(values, mask))], dim=-1)
        found = sampler.preactivations(values, mask)
        span = sampler.preactivations(values, mask, span=(0, 6))
        by_step = sampler.b_in + sum(sampler.step_term(t, values[0, t]) for t in range(6))
    assert dense.shape == (1, 32)  # encoder and past branch side by side
    for got in (found, span, by_step[None]):
        torch.testing.assert_close(got, dense, rtol=1e-5, atol=1e-6)


def test_sampler_follows_weight_updates():
    """Training changes weights in place; the next prediction must use the new ones."""
    net = _net().eval()
    b = _batch()
    eps = torch.randn(2, 5, 4)
    before = net.sampler().sample_steps(b["inputs"], b["input_mask"], eps)
    with torch.no_grad():
        net.head[1][-1].bias.add_(1.0)  # +1 standardised unit on every output
    after = net.sampler().sample_steps(b["inputs"], b["input_mask"], eps)
    torch.testing.assert_close(after - before, torch.tensor([2.0, 1.0, 0.5]).expand_as(after),
                               rtol=1e-5, atol=1e-5)


def test_latent_log_variance_is_capped_when_sampling():
    from tvae.nets.tvae_sampler import LOGVAR_MAX

    net = _net().eval()
    with torch.no_grad():
        net.enc_logvar.bias.fill_(1e4)  # an absurd input would drive it there
        sampler = net.sampler()
        b = _batch()
        _, log_std, _ = sampler.summarise(sampler.preactivations(b["inputs"][:1],
                                                                 torch.ones(1, 12, dtype=bool)))
    assert (log_std == LOGVAR_MAX / 2).all()  # σ_z = e^10


def test_latent_temperature_scales_the_latent_spread_only():
    """τ multiplies σ_z: the same draws give z = μ + τσε, in the sampler as in the module."""
    import dataclasses

    net = _net().eval()
    hot = TrajectoryVAE(dataclasses.replace(net.config, latent_temperature=0.5))
    hot.load_state_dict(net.state_dict())
    b = _batch()
    eps = torch.randn(6, 5, 4)
    with torch.no_grad():
        want = net.decode_draws(b["inputs"], b["input_mask"], 0.5 * eps)
        got = hot.sampler().sample_steps(b["inputs"], b["input_mask"], eps)
        ref = hot.decode_draws(b["inputs"], b["input_mask"], eps)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ref, want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="latent_temperature must be a positive"):
        dataclasses.replace(net.config, latent_temperature=0.0).validate()


@pytest.mark.parametrize("steps", [np.arange(3, 12), np.array([0, 7, 11])])  # dense, scattered
def test_bfloat16_sampler_is_the_same_model_to_its_rounding_with_or_without_packing(steps):
    """bfloat16 decodes with oneDNN's packed weights where it can, else with addmm: both are
    the float32 function up to bfloat16 rounding (here through a hidden layer and the output
    layer), and equal to each other."""
    import copy

    net = _net(decoder_out_hidden=(16, 8)).eval()
    b = _batch()
    eps = torch.randn(30, 5, 4)
    with torch.no_grad():
        want = net.sampler().sample_steps(b["inputs"], b["input_mask"], eps, steps)
        fast = net.sampler(torch.bfloat16)
        assert fast.hidden[0][0].dtype == torch.bfloat16
        assert (fast.packed is not None) == torch.ops.mkldnn._is_mkldnn_bf16_supported()
        got = fast.sample_steps(b["inputs"], b["input_mask"], eps, steps)
        plain = copy.copy(fast)
        plain.packed = None
        unpacked = plain.sample_steps(b["inputs"], b["input_mask"], eps, steps)
    scale = torch.tensor(net.config.scale)
    rel = ((got - want).abs() / scale).max()
    assert 1e-5 < rel < 0.02  # it rounds, to bfloat16's 2^-9 through two layers
    torch.testing.assert_close(got, unpacked, rtol=0, atol=1e-6)
    assert "_samplers" not in copy.deepcopy(net).__dict__  # caches are not copied


def test_bfloat16_without_native_products_warns_that_it_is_slower(monkeypatch):
    import warnings

    import tvae.nets.tvae_sampler as sampler_module

    net = _net().eval()
    monkeypatch.setattr(sampler_module, "_packed", lambda weight, bias: None)
    with pytest.warns(RuntimeWarning, match="no native bfloat16 products"):
        net.sampler(torch.bfloat16)
    monkeypatch.setattr(sampler_module, "_packed", lambda weight, bias: object())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sampler_module.TVAESampler(net, torch.bfloat16)  # packed: nothing to say
        sampler_module.TVAESampler(net, torch.float32)


def test_a_built_sampler_is_a_frozen_copy_and_the_next_one_sees_the_change():
    """Every tensor of a sampler is a copy: an in-place update of the module (training)
    changes the module's next sampler, never one already handed out."""
    net = _net().eval()
    b = _batch()
    eps = torch.randn(3, 5, 4)
    old = net.sampler()
    before = old.sample_steps(b["inputs"], b["input_mask"], eps)
    with torch.no_grad():
        for layer in (net.z_in, net.encoder[0], net.encoder[2] if len(net.encoder) > 2 else
                      net.enc_mean, net.past_net[0]):
            layer.bias.add_(0.5)
    torch.testing.assert_close(old.sample_steps(b["inputs"], b["input_mask"], eps), before,
                               rtol=0, atol=0)
    new = net.sampler()
    assert new is not old
    torch.testing.assert_close(new.sample_steps(b["inputs"], b["input_mask"], eps),
                               net.decode_draws(b["inputs"], b["input_mask"], eps),
                               rtol=1e-5, atol=1e-5)
    net.load_state_dict(_net().state_dict())  # reloading: in-place copies, seen too
    torch.testing.assert_close(net.sampler().sample_steps(b["inputs"], b["input_mask"], eps),
                               before, rtol=1e-6, atol=1e-6)
