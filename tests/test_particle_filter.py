"""The composed belief update (Algorithm 1): equivalence, gradient routing, summaries, bad input."""

import pytest
import torch

from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter
from dpfrl.belief.particles import initial_belief, normalise_log_weights, reset_belief
from dpfrl.belief.summary import BeliefSummary
from dpfrl.perf.deferred_grad import DeferredGradLinear

OBS, ACT = 5, 3


def make_filter(dtype=torch.float64, **overrides):
    torch.manual_seed(0)
    config = BeliefConfig(hidden_size=8, num_particles=overrides.pop("num_particles", 4), **overrides)
    return ParticleFilter(config, OBS, ACT).to(dtype)


def inputs(t=6, b=3, dtype=torch.float64, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(t, b, OBS, generator=g, dtype=dtype), torch.randn(t, b, ACT, generator=g, dtype=dtype)


VARIANTS = [
    {},
    {"cell": "pflstm"},
    {"activation": "relu"},
    {"summary": "mean"},
    {"summary": "gru"},
    {"mgf_activation": "relu"},
    {"mgf_output": "value"},
    {"resample": False},
    {"num_particles": 1},
    {"fobs_input": "obs_action"},
    {"fobs_hidden": 6},
]


@pytest.mark.parametrize("overrides", VARIANTS)
def test_step_by_step_equals_unroll_with_reset(overrides):
    pf = make_filter(**dict(overrides))
    obs, act = inputs()
    starts = torch.zeros(6, 3, dtype=torch.bool)
    starts[0] = True
    starts[3, 1] = True  # episode reset in the middle for env 1
    belief0 = pf.initial_belief(3)
    g1 = torch.Generator().manual_seed(42)
    final, feats, _ = pf.unroll(belief0, obs, act, starts, g1)
    g2 = torch.Generator().manual_seed(42)
    belief, step_feats = belief0, []
    for t in range(6):
        belief = reset_belief(belief, starts[t])
        belief, f = pf.step(belief, obs[t], act[t], g2)
        step_feats.append(f)
        torch.testing.assert_close(torch.logsumexp(belief.log_weights, -1), torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(torch.stack(step_feats), feats, rtol=0, atol=0)
    torch.testing.assert_close(belief.particles, final.particles, rtol=0, atol=0)
    assert feats.shape == (6, 3, pf.feature_size)
    assert torch.isfinite(feats).all()


PARAMETERS = {
    "transition.x_proj.weight", "transition.x_proj.bias", "transition.h_proj.weight", "transition.n_proj.weight",
    "compatibility.h_proj.weight", "compatibility.x_proj.weight", "compatibility.x_proj.bias", "summary.locations.weight",
}
SHARED_OVER_PARTICLES = {"compatibility.x_proj.weight", "compatibility.x_proj.bias"}
"""The x part of log f_obs = W_h h + W_x x + b_o is the same for the K particles of an env, so it cancels in the
weight normalisation: its gradient is zero up to rounding (about 1e-16 here), whatever the loss."""


def unroll_and_backward(pf, t=6, starts=None, loss=lambda feats: feats.pow(2).sum(), seed=0):
    """One unroll from the initial belief and a *complete* ``.backward()`` (the deferred weight gradients of
    ``DeferredGradLinear`` are written when the pass ends); returns (feats, obs, act) with input gradients."""
    obs, act = inputs(t=t)
    obs.requires_grad_(True)
    act.requires_grad_(True)
    if starts is None:
        starts = torch.zeros(t, 3, dtype=torch.bool)
    _, feats, _ = pf.unroll(pf.initial_belief(3), obs, act, starts, torch.Generator().manual_seed(seed))
    loss(feats).backward()
    return feats, obs, act


def test_gradients_reach_fobs_through_resampled_weights_and_transition():
    pf = make_filter(alpha=0.5)
    _, obs, act = unroll_and_backward(pf)
    assert {name for name, _ in pf.named_parameters()} == PARAMETERS  # a new parameter needs a routing decision here
    for name, p in pf.named_parameters():
        if name.startswith(("compatibility", "transition")):
            assert p.grad is not None, name
            assert torch.isfinite(p.grad).all(), name
            if name in SHARED_OVER_PARTICLES:
                # the old `p.grad.abs().sum() > 0` held on rounding noise only; the true gradient is zero
                assert p.grad.abs().max() < 1e-12, name
            else:
                assert p.grad.abs().sum() > 1e-3, name
    assert pf.summary.locations.weight.grad.abs().sum() > 1e-3
    # the inputs get gradients too: both go through the transition's deferred x_proj (sent on after the pass)
    assert obs.grad.abs().min() > 0 and act.grad.abs().min() > 0


def test_fobs_gradient_comes_only_through_weights():
    """f_obs only changes weights; with resampling at alpha=1 new weights are uniform, so the only
    gradient path to f_obs left is through which particles... none: it must then be exactly zero."""
    pf = make_filter(alpha=1.0)
    obs, act = inputs(t=1)
    _, feats, _ = pf.unroll(pf.initial_belief(3), obs, act, torch.zeros(1, 3, dtype=torch.bool))
    feats.sum().backward()
    assert pf.compatibility.h_proj.weight.grad is None or torch.all(pf.compatibility.h_proj.weight.grad == 0)
    # Stronger: f_obs is in the graph (the gradient is a tensor, not None: the pass reached it, the deferred
    # x_proj's included), and it is exactly zero: log w - log q = 0 at alpha = 1 cancels in autograd exactly.
    for name, p in pf.compatibility.named_parameters():
        assert p.grad is not None, name
        assert torch.count_nonzero(p.grad) == 0, name
    # the transition's input projection (deferred) and the summary do get a gradient, once backward has returned
    for p in (pf.transition.x_proj.weight, pf.transition.x_proj.bias, pf.summary.locations.weight):
        assert p.grad is not None and p.grad.abs().sum() > 1e-3
    # from the initial belief (all particles h = 0) the h-parts of the first transition get exactly zero: G^T h = 0
    assert torch.count_nonzero(pf.transition.h_proj.weight.grad) == 0
    assert torch.count_nonzero(pf.transition.n_proj.weight.grad) == 0


def test_fobs_gradient_stays_exactly_zero_over_steps_at_alpha_1():
    """Two steps: now h_1 != 0, so the transition's h-parts get gradient, and f_obs still none."""
    pf = make_filter(alpha=1.0)
    unroll_and_backward(pf, t=2)
    for name, p in pf.named_parameters():
        assert p.grad is not None, name
        if name.startswith("compatibility"):
            assert torch.count_nonzero(p.grad) == 0, name
        else:
            assert p.grad.abs().sum() > 1e-3, name


def test_deferred_projections_get_their_gradient_when_backward_returns():
    """transition.x_proj and compatibility.x_proj are DeferredGradLinear: their .grad is still None while the
    pass runs (when a plain parameter's gradient is accumulated) and written before ``.backward()`` returns."""
    pf = make_filter(alpha=0.5)
    deferred = {"transition.x_proj": pf.transition.x_proj, "compatibility.x_proj": pf.compatibility.x_proj}
    assert all(isinstance(m, DeferredGradLinear) and m.deferred for m in deferred.values())
    seen_mid_pass = []
    pf.compatibility.h_proj.weight.register_hook(
        lambda grad: seen_mid_pass.append({k: m.weight.grad is None for k, m in deferred.items()}))
    unroll_and_backward(pf)
    assert seen_mid_pass == [{"transition.x_proj": True, "compatibility.x_proj": True}]
    for name, m in deferred.items():
        assert m.weight.grad is not None and m.bias.grad is not None, name
    assert pf.transition.x_proj.weight.grad.abs().sum() > 1e-3


def test_deferred_and_plain_projections_give_the_same_gradients_through_the_filter():
    grads = []
    for use_deferred in (True, False):
        pf = make_filter(alpha=0.5)
        for m in pf.modules():
            if isinstance(m, DeferredGradLinear):
                m.deferred = use_deferred
        _, obs, act = unroll_and_backward(pf)
        grads.append({"obs": obs.grad, "act": act.grad, **{n: p.grad for n, p in pf.named_parameters()}})
    deferred, plain = grads
    assert set(deferred) == set(plain)
    for name in deferred:
        torch.testing.assert_close(deferred[name], plain[name], rtol=1e-10, atol=1e-12, msg=name)


def test_gradients_respect_env_separation_and_episode_resets():
    """Env 1 restarts at step 3: no gradient from steps >= 3 reaches its earlier inputs, nor any env's inputs
    another env's loss; env 0 (no reset) keeps its path back to step 0."""
    starts = torch.zeros(6, 3, dtype=torch.bool)
    starts[3, 1] = True
    pf = make_filter(alpha=0.5)
    _, obs, act = unroll_and_backward(pf, starts=starts, loss=lambda f: f[3:, :2].pow(2).sum())
    for grad in (obs.grad, act.grad):
        assert torch.count_nonzero(grad[:3, 1]) == 0  # cut by the reset
        assert torch.count_nonzero(grad[:, 2]) == 0  # env 2 is not in the loss
        assert grad[:3, 0].abs().min() > 0 and grad[3:, :2].abs().min() > 0


def test_same_generator_seed_is_deterministic_and_noise_varies():
    pf = make_filter()
    obs, act = inputs()
    starts = torch.zeros(6, 3, dtype=torch.bool)
    a = pf.unroll(pf.initial_belief(3), obs, act, starts, torch.Generator().manual_seed(3))[1]
    b = pf.unroll(pf.initial_belief(3), obs, act, starts, torch.Generator().manual_seed(3))[1]
    c = pf.unroll(pf.initial_belief(3), obs, act, starts, torch.Generator().manual_seed(4))[1]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_particles_diverge_from_identical_start():
    pf = make_filter(resample=False)
    obs, act = inputs(t=1)
    belief, _ = pf.step(pf.initial_belief(3), obs[0], act[0], torch.Generator().manual_seed(0))
    assert belief.particles.std(dim=1).min() > 0


def test_mgf_equals_direct_computation_for_small_values():
    summary = BeliefSummary("mgf", 4, num_features=6, mgf_output="value").double()
    g = torch.Generator().manual_seed(0)
    h = 0.3 * torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    log_w = normalise_log_weights(torch.randn(2, 5, generator=g, dtype=torch.float64))
    w = log_w.exp()
    v = summary.locations.weight  # [m, H]
    direct = (w[..., None] * torch.exp(h @ v.T)).sum(1)
    out = summary(h, log_w)
    torch.testing.assert_close(out[:, :4], (w[..., None] * h).sum(1))
    torch.testing.assert_close(out[:, 4:], direct)
    log_summary = BeliefSummary("mgf", 4, num_features=6).double()
    log_summary.load_state_dict(summary.state_dict())
    torch.testing.assert_close(log_summary(h, log_w)[:, 4:], direct.log())


@pytest.mark.parametrize("output", ["log", "value"])
def test_mgf_finite_for_large_particles_and_tiny_weights(output):
    summary = BeliefSummary("mgf", 4, num_features=16, mgf_output=output)
    h = 100 * torch.randn(3, 5, 4)
    log_w = normalise_log_weights(torch.tensor([[0.0, -80.0, -80.0, -80.0, -80.0]] * 3))
    h.requires_grad_(True)
    out = summary(h, log_w)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(h.grad).all()


def test_float32_and_k1_everywhere():
    pf = make_filter(dtype=torch.float32, num_particles=1)
    obs, act = inputs(dtype=torch.float32)
    _, feats, logw = pf.unroll(pf.initial_belief(3), obs, act, torch.zeros(6, 3, dtype=torch.bool))
    assert feats.dtype == torch.float32 and torch.all(logw == 0)


def test_bad_inputs_raise_value_errors():
    pf = make_filter()
    belief = pf.initial_belief(3)
    obs, act = inputs(t=1)
    with pytest.raises(ValueError, match="obs_code"):
        pf.step(belief, obs[0, :, :2], act[0])
    with pytest.raises(ValueError, match="action_code"):
        pf.step(belief, obs[0], act[0, :2])
    bad = obs[0].clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="obs_code.*finite"):
        pf.step(belief, bad, act[0])
    with pytest.raises(ValueError, match="belief"):
        pf.step(initial_belief(3, 2, 8, dtype=torch.float64), obs[0], act[0])
    with pytest.raises(ValueError, match="num_particles"):
        BeliefConfig(num_particles=0)
    with pytest.raises(ValueError, match="alpha"):
        BeliefConfig(alpha=2.0)
    with pytest.raises(ValueError, match="summary"):
        BeliefConfig(summary="max")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_step_matches_shapes():
    pf = make_filter(dtype=torch.float32).cuda()
    obs, act = inputs(dtype=torch.float32)
    g = torch.Generator(device="cuda").manual_seed(0)
    _, feats, _ = pf.unroll(pf.initial_belief(3), obs.cuda(), act.cuda(), torch.zeros(6, 3, dtype=torch.bool).cuda(), g)
    assert feats.is_cuda and torch.isfinite(feats).all()


def _weight_ratio_after_obs_update(pf, hidden, obs_code):
    """log w_0 - log w_1 after one f_obs update of a uniform belief with the given particles."""
    belief = initial_belief(hidden.shape[0], hidden.shape[1], hidden.shape[2], dtype=hidden.dtype)
    belief = pf.compatibility(belief, hidden, obs_code)
    return belief.log_weights[:, 0] - belief.log_weights[:, 1]


def test_linear_fobs_weight_ratios_do_not_depend_on_the_observation():
    pf = make_filter()
    g = torch.Generator().manual_seed(3)
    hidden = torch.randn(1, 4, 8, generator=g, dtype=torch.float64).expand(5, 4, 8)
    obs_codes = torch.randn(5, OBS, generator=g, dtype=torch.float64) * 10  # five very different observations
    ratios = _weight_ratio_after_obs_update(pf, hidden, obs_codes)
    torch.testing.assert_close(ratios, ratios[:1].expand(5), rtol=0, atol=1e-12)
    w_h = pf.compatibility.h_proj.weight[0]  # the ratio is exp(W_h (h_0 - h_1)), nothing else
    torch.testing.assert_close(ratios[0], (hidden[0, 0] - hidden[0, 1]) @ w_h)


def test_mlp_fobs_matches_its_formula_and_lets_the_observation_move_the_weights():
    pf = make_filter(fobs_hidden=6)
    f = pf.compatibility
    g = torch.Generator().manual_seed(3)
    hidden = torch.randn(5, 4, 8, generator=g, dtype=torch.float64)
    obs_code = torch.randn(5, OBS, generator=g, dtype=torch.float64)
    got = f.log_compatibility(hidden, obs_code)
    w1 = torch.cat([f.h_proj.weight, f.x_proj.weight], dim=1)  # W_1 on [h, enc(o)]
    for b in range(5):
        for k in range(4):
            pre = w1 @ torch.cat([hidden[b, k], obs_code[b]]) + f.x_proj.bias
            want = f.out.weight[0] @ torch.relu(pre) + f.out.bias[0]
            torch.testing.assert_close(got[b, k], want)
    same_particles = hidden[:1].expand(5, 4, 8)
    ratios = _weight_ratio_after_obs_update(pf, same_particles, obs_code * 10)
    assert (ratios - ratios[0]).abs().max() > 1e-3  # the same particles, weighted differently per observation


def test_mlp_fobs_gets_gradients_in_every_layer():
    pf = make_filter(fobs_hidden=6)
    obs, act = inputs()
    _, feats, _ = pf.unroll(pf.initial_belief(3), obs, act, torch.zeros(6, 3, dtype=torch.bool),
                            torch.Generator().manual_seed(0))
    feats.sum().backward()
    for name in ("h_proj", "x_proj", "out"):
        grad = getattr(pf.compatibility, name).weight.grad
        assert grad is not None and grad.abs().sum() > 0, name


@pytest.mark.parametrize("value", [-1, 1.5, True])
def test_bad_fobs_hidden(value):
    with pytest.raises(ValueError, match="model.belief.fobs_hidden: expected an integer >= 0"):
        BeliefConfig(fobs_hidden=value)
