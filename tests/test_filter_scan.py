"""The particle filter's sequence as one scan in C (dpfrl.belief.filter_scan): the same function and gradients as the
operator-by-operator steps, where it applies and where it does not."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dpfrl.belief.filter_scan import scan_applies
from dpfrl.belief.noise import StepNoise
from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter
from dpfrl.belief.particles import ParticleBelief
from dpfrl.perf import native

needs_c = pytest.mark.skipif(native.pf_kernels() is None, reason="no C compiler for the C loops")
T, B, K, H, D, A = 7, 3, 5, 16, 6, 2

CASES = [{}, {"alpha": 1.0}, {"alpha": 0.0}, {"resample": False}, {"activation": "relu"},
         {"alpha": 0.9, "min_std": 0.1}]


def _inputs(dtype, seed=1):
    g = torch.Generator().manual_seed(seed)
    starts = torch.rand(T, B, generator=g) < 0.25
    starts[2, 1] = True
    noise = StepNoise(torch.randn(T, B, K, H, dtype=dtype, generator=g), torch.rand(T, B, K, dtype=dtype, generator=g))
    belief = ParticleBelief(0.5 * torch.randn(B, K, H, dtype=dtype, generator=g),
                            torch.log_softmax(torch.randn(B, K, dtype=dtype, generator=g), -1))
    obs, act = torch.randn(T, B, D, dtype=dtype, generator=g), torch.randn(T, B, A, dtype=dtype, generator=g)
    weights = [torch.randn(shape, dtype=dtype, generator=g) for shape in ((T, B, 8 + H), (B, K, H), (B, K), (T, B))]
    return obs, act, starts, noise, belief, weights


def _run(config: BeliefConfig, dtype, inputs):
    """Features, final belief and ESS of one sequence, then the gradients of a loss on all of them with respect to the
    inputs, the first belief and every parameter."""
    torch.manual_seed(0)
    pf = ParticleFilter(config, D, A).to(dtype)
    obs, act, starts, noise, belief, (w_feat, w_particles, w_lw, w_ess) = inputs
    obs, act = obs.clone().requires_grad_(), act.clone().requires_grad_()
    first = ParticleBelief(belief.particles.clone().requires_grad_(), belief.log_weights.clone().requires_grad_())
    last, features, ess, aux = pf.sequence(first, obs, act, starts, noise)
    assert aux is None
    loss = ((features * w_feat).sum() + (last.particles * w_particles).sum() + (last.log_weights * w_lw).sum()
            + (ess * w_ess).sum())
    leaves = [obs, act, first.particles, first.log_weights, *pf.parameters()]
    loss.backward()  # not autograd.grad: the input projections' gradients are deferred (dpfrl.perf.deferred_grad)
    assert all(leaf.grad is not None for leaf in leaves)
    return [features.detach(), last.particles.detach(), last.log_weights.detach(), ess.detach(),
            *(leaf.grad for leaf in leaves)]


@needs_c
@pytest.mark.parametrize("options", CASES, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "paper")
@pytest.mark.parametrize(("dtype", "tol"), [(torch.float64, 1e-12), (torch.float32, 1e-5)], ids=["f64", "f32"])
def test_the_scan_equals_the_steps_with_every_gradient(options, dtype, tol):
    config = BeliefConfig(hidden_size=H, num_particles=K, num_mgf_features=8, **options)
    inputs = _inputs(dtype)
    got = _run(config, dtype, inputs)
    want = _run(dataclasses.replace(config, native="off"), dtype, inputs)
    assert len(got) == len(want) > 10
    for i, (a, b) in enumerate(zip(got, want, strict=True)):
        scale = b.abs().max().clamp(min=1.0)  # relative where large; absolute where a gradient is 0 in exact arithmetic
        assert ((a - b).abs().max() / scale).item() < tol, f"output {i}"


@needs_c
def test_the_scan_gradients_pass_gradcheck():
    config = BeliefConfig(hidden_size=4, num_particles=3, num_mgf_features=4, alpha=0.7)
    torch.manual_seed(0)
    pf = ParticleFilter(config, 2, 1).double()
    for layer in (pf.transition.x_proj, pf.compatibility.x_proj):
        layer.deferred = False  # gradcheck differentiates with autograd.grad
    g = torch.Generator().manual_seed(3)
    t, b = 4, 2
    starts = torch.zeros(t, b, dtype=torch.bool)
    starts[2, 0] = True
    noise = StepNoise(torch.randn(t, b, 3, 4, dtype=torch.float64, generator=g),
                      torch.rand(t, b, 3, dtype=torch.float64, generator=g))
    act = torch.randn(t, b, 1, dtype=torch.float64, generator=g)

    def features(obs, h0, lw0):
        return pf.sequence(ParticleBelief(h0, lw0), obs, act, starts, noise)[1]

    obs = torch.randn(t, b, 2, dtype=torch.float64, generator=g, requires_grad=True)
    h0 = torch.randn(b, 3, 4, dtype=torch.float64, generator=g, requires_grad=True)
    lw0 = torch.log_softmax(torch.randn(b, 3, dtype=torch.float64, generator=g), -1).requires_grad_()
    assert scan_applies(pf.transition, pf.compatibility, obs)
    assert torch.autograd.gradcheck(features, (obs, h0, lw0))


@needs_c
def test_the_scan_applies_to_the_paper_configuration_only():
    x = torch.zeros(2, 3)

    def applies(**options):
        pf = ParticleFilter(BeliefConfig(hidden_size=8, num_particles=3, **options), 2, 1, obs_shape=(2,))
        return scan_applies(pf.transition, pf.compatibility, x)

    assert applies() and applies(activation="relu") and applies(resample=False)
    assert not applies(cell="pflstm") and not applies(cell="pfgru-authors")
    assert not applies(fobs="bilinear") and not applies(fobs="mlp", fobs_hidden=4)
    assert not applies(compatibility="generative")
    pf = ParticleFilter(BeliefConfig(hidden_size=8, num_particles=3), 2, 1)
    assert not scan_applies(pf.transition, pf.compatibility, x.half())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not scan_applies(pf.transition, pf.compatibility, x)


@needs_c
def test_the_contrastive_aux_and_native_off_keep_the_steps(monkeypatch):
    calls = []
    import dpfrl.belief.particle_filter as module

    real = module.filter_scan
    monkeypatch.setattr(module, "filter_scan", lambda *a, **k: calls.append(1) or real(*a, **k))
    obs, act, starts, noise, belief, _ = _inputs(torch.float32)
    config = BeliefConfig(hidden_size=H, num_particles=K, num_mgf_features=8)
    ParticleFilter(config, D, A).sequence(belief, obs, act, starts, noise)
    assert calls == [1]
    _, _, _, aux = ParticleFilter(config, D, A).sequence(belief, obs, act, starts, noise, aux=True)
    assert aux is not None and calls == [1]
    ParticleFilter(dataclasses.replace(config, native="off"), D, A).sequence(belief, obs, act, starts, noise)
    assert calls == [1]


def test_without_a_compiler_the_sequence_runs_its_steps(monkeypatch):
    monkeypatch.setattr(native, "_compiler", lambda: None)
    native.pf_kernels.cache_clear()
    try:
        obs, act, starts, noise, belief, _ = _inputs(torch.float32)
        pf = ParticleFilter(BeliefConfig(hidden_size=H, num_particles=K, num_mgf_features=8), D, A)
        assert not scan_applies(pf.transition, pf.compatibility, obs)
        assert pf.sequence(belief, obs, act, starts, noise)[1].shape == (T, B, 8 + H)
    finally:
        native.pf_kernels.cache_clear()


def test_native_must_be_auto_or_off():
    with pytest.raises(ValueError, match=r"model\.belief\.native"):
        BeliefConfig(native="on")
