"""dpfrl.perf.optim.RMSprop and Adam: the same bits as torch.optim.RMSprop and torch.optim.Adam."""

import copy

import pytest
import torch

from dpfrl.perf.flat_params import flat_view, flatten_parameters
from dpfrl.perf.optim import Adam, RMSprop


def _params(seed: int):
    torch.manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(40, 30)), torch.nn.Parameter(torch.randn(7)),
            torch.nn.Parameter(torch.randn(3, 3))]


def _grads(step: int, params):
    gen = torch.Generator().manual_seed(100 + step)
    grads = []
    for i, p in enumerate(params):
        g = torch.randn(p.shape, generator=gen) * 10.0 ** -(step % 4)
        g.view(-1)[: g.numel() // 2] = 0.0  # exact zeros, as dead ReLU inputs give
        g.view(-1)[0] = 1e-20 if step < 3 else 0.0  # v decays through tiny values to zero
        grads.append(None if (i == 2 and step % 3 == 1) else g)  # a parameter without a gradient
    return grads


def _step_side_by_side(ours, ours_p, theirs, torch_p, steps: int) -> None:
    """Give both optimisers the same gradients for ``steps`` steps; parameters and state must stay equal bits."""
    for step in range(steps):
        for params in (ours_p, torch_p):
            for p, g in zip(params, _grads(step, params), strict=True):
                p.grad = None if g is None else g.clone()
        ours.step()
        theirs.step()
        for a, b in zip(ours_p, torch_p, strict=True):
            assert torch.equal(a, b), step
    for a, b in zip(ours_p, torch_p, strict=True):
        for key, value in theirs.state[b].items():
            assert torch.equal(ours.state[a][key], value), key
            assert ours.state[a][key].dtype == value.dtype, key


@pytest.mark.parametrize("options", [{}, {"eps": 1e-8}, {"momentum": 0.9}, {"centered": True}])
def test_parameters_and_state_equal_torch_rmsprop_bit_for_bit(options):
    ours_p, torch_p = _params(0), _params(0)
    ours = RMSprop(ours_p, lr=1e-2, alpha=0.99, eps=options.pop("eps", 1e-5), **options)
    theirs = torch.optim.RMSprop(torch_p, lr=1e-2, alpha=0.99, eps=ours.defaults["eps"], **options)
    _step_side_by_side(ours, ours_p, theirs, torch_p, steps=25)


def test_state_dicts_are_interchangeable_with_torch_rmsprop():
    ours_p, torch_p = _params(1), _params(1)
    theirs = torch.optim.RMSprop(torch_p, lr=1e-3, eps=1e-5)
    for p, g in zip(torch_p, _grads(0, torch_p), strict=True):
        p.grad = g
    theirs.step()
    for a, b in zip(ours_p, torch_p, strict=True):
        a.data.copy_(b.data)
    ours = RMSprop(ours_p, lr=1e-3, eps=1e-5)
    ours.load_state_dict(copy.deepcopy(theirs.state_dict()))  # load_state_dict would share the tensors
    for params in (ours_p, torch_p):
        for p, g in zip(params, _grads(1, params), strict=True):
            p.grad = None if g is None else g.clone()
    ours.step()
    theirs.step()
    assert all(torch.equal(a, b) for a, b in zip(ours_p, torch_p, strict=True))
    assert set(torch.optim.RMSprop(_params(2)).state_dict()) == set(ours.state_dict())


@pytest.mark.parametrize("options", [{}, {"eps": 1e-5, "lr": 3e-4}, {"amsgrad": True}, {"weight_decay": 0.1}])
def test_adam_parameters_and_state_equal_torch_adam_bit_for_bit(options):
    ours_p, torch_p = _params(3), _params(3)
    options = {"lr": 1e-2, **options}
    ours, theirs = Adam(ours_p, **options), torch.optim.Adam(torch_p, **options)
    _step_side_by_side(ours, ours_p, theirs, torch_p, steps=25)


def _flat_params(seed: int):
    """:func:`_params` laid out in one buffer, as the trainer lays out a model's parameters."""
    module = torch.nn.Module()
    for i, p in enumerate(_params(seed)):
        module.register_parameter(f"p{i}", p)
    assert flatten_parameters(module) is not None
    return list(module.parameters())


@pytest.mark.parametrize("kind", ["rmsprop", "adam"])
def test_parameters_in_one_buffer_step_as_one_tensor_with_torchs_bits(kind, monkeypatch):
    ours_p, torch_p = _flat_params(4), _params(4)
    make = (RMSprop, torch.optim.RMSprop) if kind == "rmsprop" else (Adam, torch.optim.Adam)
    ours, theirs = make[0](ours_p, lr=1e-2, eps=1e-5), make[1](torch_p, lr=1e-2, eps=1e-5)
    flat_steps = []
    step_flat = type(ours)._step_flat
    monkeypatch.setattr(type(ours), "_step_flat", lambda self, *a: flat_steps.append(1) or step_flat(self, *a))
    for step in range(12):
        for params in (ours_p, torch_p):
            for p, g in zip(params, _grads(step, params), strict=True):
                p.grad = g.clone() if g is not None else torch.zeros_like(p)  # every parameter has a gradient
        ours.step()
        theirs.step()
        assert all(torch.equal(a, b) for a, b in zip(ours_p, torch_p, strict=True)), step
    assert len(flat_steps) == 12
    flat = ours.flat_tensors()
    assert flat is not None and flat[0].numel() == sum(p.numel() for p in ours_p)
    for a, b in zip(ours_p, torch_p, strict=True):
        for key, value in theirs.state[b].items():
            assert torch.equal(ours.state[a][key], value), key
    # a loaded state (separate tensors) is laid out in one buffer again at the next step, with the same bits
    ours.load_state_dict(copy.deepcopy(theirs.state_dict()))
    assert ours.flat_tensors() is None
    for params in (ours_p, torch_p):
        for p in params:
            p.grad = torch.full_like(p, 0.25)
    ours.step()
    theirs.step()
    assert all(torch.equal(a, b) for a, b in zip(ours_p, torch_p, strict=True))
    assert len(flat_steps) == 13 and ours.flat_tensors() is not None


def test_a_parameter_without_a_gradient_steps_the_group_per_tensor_as_torch_does():
    ours_p, torch_p = _flat_params(5), _params(5)
    ours, theirs = Adam(ours_p, lr=1e-2), torch.optim.Adam(torch_p, lr=1e-2)
    _step_side_by_side(ours, ours_p, theirs, torch_p, steps=10)  # parameter 2 lacks a gradient at some steps


def test_flatten_parameters_keeps_values_shapes_and_state_dict():
    module = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
    before = {k: v.clone() for k, v in module.state_dict().items()}
    flat = flatten_parameters(module)
    assert flat is not None and flat.numel() == sum(v.numel() for v in before.values())
    assert all(torch.equal(module.state_dict()[k], v) for k, v in before.items())
    assert flat_view(list(module.parameters())) is not None
    assert flat_view([module[0].weight, module[2].weight]) is None  # not end to end
    module.load_state_dict({k: v + 1 for k, v in before.items()})  # copies into the views
    assert torch.equal(flat, torch.cat([(v + 1).reshape(-1) for v in before.values()]))
    mixed = torch.nn.Linear(2, 2)
    mixed.bias = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    assert flatten_parameters(mixed) is None


def test_clip_grad_norm_equals_torchs_bits():
    from dpfrl.training.losses import clip_grad_norm

    for max_norm in (0.5, 1e6):  # clipping, and a factor clamped to 1
        ours_p, torch_p = _params(6), _params(6)
        for params in (ours_p, torch_p):
            for p, g in zip(params, _grads(0, params), strict=True):
                p.grad = None if g is None else g.clone() * 3
        assert torch.equal(clip_grad_norm(ours_p, max_norm), torch.nn.utils.clip_grad_norm_(torch_p, max_norm))
        assert all(torch.equal(a.grad, b.grad) for a, b in zip(ours_p, torch_p, strict=True))


def test_the_trainer_steps_its_policy_as_one_tensor(tmp_path):
    from dpfrl.training.trainer import Trainer
    from tests.helpers import tiny_config

    trainer = Trainer(tiny_config(total_steps=40), tmp_path, progress=False)
    trainer.update(trainer.collect())
    flat = trainer.optimizer.flat_tensors()
    assert flat is not None and flat[0].numel() == sum(p.numel() for p in trainer.model.parameters())
