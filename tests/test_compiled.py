"""The compiled belief step (model.belief.compile): the same function as the eager one, and its config errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dpfrl.belief.noise import StepNoise
from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter
from dpfrl.perf import compiled
from dpfrl.perf.compiled import compiler_missing

needs_compiler = pytest.mark.skipif(compiler_missing("cpu") is not None, reason="no C++ compiler for torch.compile")


def _filters(**options):
    eager = BeliefConfig(hidden_size=8, num_particles=4, num_mgf_features=6, **options)
    torch.manual_seed(0)
    a = ParticleFilter(eager, 5, 3)
    b = ParticleFilter(dataclasses.replace(eager, compile="on"), 5, 3)
    b.load_state_dict(a.state_dict())
    return a, b


def _sequence_and_grads(pf, inputs):
    obs, act, starts, noise = inputs
    pf.zero_grad()
    obs = obs.clone().requires_grad_()
    _, features, ess, aux = pf.sequence(pf.initial_belief(obs.shape[1]), obs, act, starts, noise, aux=True)
    (features.square().sum() + ess.sum() + aux["fobs_prior"].sum()).backward()
    return features.detach(), obs.grad, {n: p.grad.clone() for n, p in pf.named_parameters() if p.grad is not None}


@needs_compiler
@pytest.mark.parametrize(("fobs", "compile_steps"), [("linear", 4), ("bilinear", 4), ("linear", 1)])
def test_compiled_sequence_equals_eager_with_gradients(fobs, compile_steps):
    """6 steps: with compile_steps 4, a chunk of 4 (a reset inside it) and a last chunk of 2; 1: a graph per step."""
    eager, comp = _filters(fobs=fobs, compile_steps=compile_steps)
    g = torch.Generator().manual_seed(1)
    t, b = 6, 3
    starts = torch.zeros(t, b, dtype=torch.bool)
    starts[0], starts[3, 1] = True, True
    inputs = (torch.randn(t, b, 5, generator=g), torch.randn(t, b, 3, generator=g), starts,
              StepNoise(torch.randn(t, b, 4, 8, generator=g), torch.rand(t, b, 4, generator=g)))
    want, got = _sequence_and_grads(eager, inputs), _sequence_and_grads(comp, inputs)
    torch.testing.assert_close(got[0], want[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got[1], want[1], rtol=1e-4, atol=1e-5)
    assert got[2].keys() == want[2].keys() and len(want[2]) > 5
    for name in want[2]:
        torch.testing.assert_close(got[2][name], want[2][name], rtol=1e-4, atol=1e-5, msg=name)
    assert comp._compiled_update(torch.device("cpu")) is not None and eager._compiled_update(torch.device("cpu")) is None
    assert (comp._compiled_chunk(torch.device("cpu")) is not None) == (compile_steps > 1)


@needs_compiler
def test_compiled_acting_step_equals_eager_and_is_deterministic():
    eager, comp = _filters()
    g = torch.Generator().manual_seed(2)
    obs, act = torch.randn(4, 3, 5, generator=g), torch.randn(4, 3, 3, generator=g)
    noise = [StepNoise(torch.randn(3, 4, 8, generator=g), torch.rand(3, 4, generator=g)) for _ in range(4)]

    def act_steps(pf):
        belief, out = pf.initial_belief(3), []
        with torch.no_grad():
            for t in range(4):
                belief, features, diagnostics, _ = pf.step_with_aux(belief, obs[t], act[t], noise=noise[t])
                out += [features, belief.particles, belief.log_weights, diagnostics["ess_before_resampling"]]
        return out

    want, got, again = act_steps(eager), act_steps(comp), act_steps(comp)
    for w, c, a in zip(want, got, again, strict=True):
        torch.testing.assert_close(c, w, rtol=1e-5, atol=1e-5)
        assert torch.equal(c, a)


def test_compile_on_without_a_compiler_is_refused_in_one_line(monkeypatch):
    monkeypatch.setattr(compiled.shutil, "which", lambda name: None)
    monkeypatch.setattr(compiled.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ValueError, match=r"^model\.belief\.compile=on: compiling on a CPU needs a C\+\+ compiler") as err:
        BeliefConfig(compile="on")
    assert "\n" not in str(err.value)
    # auto falls back to the eager step, and says nothing
    pf = ParticleFilter(BeliefConfig(hidden_size=8, num_particles=4, num_mgf_features=6, compile="auto"), 5, 3)
    assert pf._compiled_update(torch.device("cpu")) is None


def test_unknown_compile_value_lists_the_choices():
    with pytest.raises(ValueError, match=r"^model\.belief\.compile: expected one of off, on, auto, got .yes.$"):
        BeliefConfig(compile="yes")


def test_compile_steps_must_be_a_positive_integer():
    with pytest.raises(ValueError, match=r"^model\.belief\.compile_steps: expected an integer >= 1, got 0$"):
        BeliefConfig(compile_steps=0)


def test_paper_presets_keep_the_eager_step_and_the_generic_presets_compile_where_they_can():
    from dpfrl.experiments.presets import get_preset

    for name in ("mountain-hike-l0", "mountain-hike-l100", "flickering-atari-Pong", "cue-memory"):
        assert get_preset(name).model.belief.compile == "off", name
    for name in ("generic", "generic-continuous"):
        assert get_preset(name).model.belief.compile == "auto", name
