"""The authors' code's variants (docs/equations.md "The authors' code's variants"): each option, its default
and its validation."""

import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter
from dpfrl.belief.transition import AuthorsPFGRUCell, make_transition
from dpfrl.envs.factory import make_vec_env
from dpfrl.envs.mountain_hike import MountainHikeVecEnv
from dpfrl.errors import ConfigError, EnvError
from dpfrl.models.actor_critic import ActorCritic, ModelConfig
from dpfrl.networks.batchnorm import EncoderBatchNorm, frozen_running_stats
from dpfrl.perf.deferred_grad import DeferredGradLinear
from dpfrl.training.config import AlgoConfig, apply_overrides
from dpfrl.training.returns import gae_advantages, n_step_returns


# ----------------------------------------------------------------------------- noise_vector
def _noise_rows(env, steps=6):
    obs, _ = env.reset(seed=3)
    rows = [obs[:, 2:]]
    for _ in range(steps):
        obs, *_ = env.step(np.zeros((env.num_envs, 2), np.float32))
        rows.append(obs[:, 2:])
    return np.stack(rows)  # [T, N, l]


def test_shared_noise_vector_is_shared_across_envs_and_independent_is_not():
    shared = _noise_rows(MountainHikeVecEnv(num_envs=5, noise_length=7, max_steps=3, noise_vector="shared"))
    indep = _noise_rows(MountainHikeVecEnv(num_envs=5, noise_length=7, max_steps=3))
    assert np.array_equal(shared, np.broadcast_to(shared[:, :1], shared.shape))  # incl. autoreset steps
    assert not np.array_equal(shared[1:], shared[:-1])  # a new vector every step
    assert all(not np.allclose(indep[:, 0], indep[:, i]) for i in range(1, 5))
    assert np.array_equal(shared[:, 0], indep[:, 0])  # env 0's own draw is the shared one
    assert np.abs(shared).max() <= 10.0


def test_shared_noise_leaves_positions_unchanged():
    def positions(mode):
        env = MountainHikeVecEnv(num_envs=3, noise_length=4, noise_vector=mode)
        obs, _ = env.reset(seed=1)
        out = [obs[:, :2]]
        for _ in range(4):
            obs, *_ = env.step(np.full((3, 2), 0.01, np.float32))
            out.append(obs[:, :2])
        return np.stack(out)

    assert np.array_equal(positions("shared"), positions("independent"))


def test_bad_noise_vector_is_a_one_line_error_naming_the_values():
    with pytest.raises(EnvError, match="noise_vector: expected one of independent, shared, got 'same'") as err:
        make_vec_env("mountain-hike", {"noise_vector": "same"}, 2, 0)
    assert "\n" not in str(err.value)


# ----------------------------------------------------------------------------- time_limit


# 3 steps of one env, truncated at step 1 (step 2 is the autoreset step; values[2] is V of the final obs)
REWARDS = torch.tensor([[1.0], [2.0], [3.0]])
VALUES = torch.tensor([[0.5], [1.0], [1.5], [2.0]])
TERMINATED = torch.zeros(3, 1, dtype=torch.bool)
TRUNCATED = torch.tensor([[False], [True], [False]])


def test_n_step_returns_terminal_vs_bootstrap_golden():
    # bootstrap: G2 = 3 + .5 * 2 = 4; G1 = 2 + .5 * V[2] = 2.75; G0 = 1 + .5 * 2.75 = 2.375
    boot = n_step_returns(REWARDS, VALUES, TERMINATED, TRUNCATED, 0.5)
    assert boot[:, 0].tolist() == [2.375, 2.75, 4.0]
    assert torch.equal(boot, n_step_returns(REWARDS, VALUES, TERMINATED, TRUNCATED, 0.5, "bootstrap"))
    # terminal: G1 = 2; G0 = 1 + .5 * 2 = 2
    term = n_step_returns(REWARDS, VALUES, TERMINATED, TRUNCATED, 0.5, time_limit="terminal")
    assert term[:, 0].tolist() == [2.0, 2.0, 4.0]


def test_gae_terminal_vs_bootstrap_golden():
    # deltas (bootstrap): 1 + .5 - .5 = 1; 2 + .75 - 1 = 1.75; 3 + 1 - 1.5 = 2.5; gamma * lam = .25, cut at step 1
    boot = gae_advantages(REWARDS, VALUES, TERMINATED, TRUNCATED, 0.5, 0.5)
    assert boot[:, 0].tolist() == [1.4375, 1.75, 2.5]
    # terminal: delta_1 = 2 - 1 = 1; A0 = 1 + .25 * 1
    term = gae_advantages(REWARDS, VALUES, TERMINATED, TRUNCATED, 0.5, 0.5, time_limit="terminal")
    assert term[:, 0].tolist() == [1.25, 1.0, 2.5]


def test_time_limit_option_reaches_a2c_and_ppo(monkeypatch):
    from helpers import tiny_config

    import dpfrl.training.a2c as a2c
    import dpfrl.training.ppo as ppo
    from dpfrl.training.trainer import Trainer

    seen = []
    for module, name in ((a2c, "n_step_returns"), (ppo, "gae_advantages")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, _real=real, **k: seen.append(a[-1]) or _real(*a, **k))
    for algo in ("a2c", "ppo"):
        config = apply_overrides(tiny_config(algo=algo), {"algo.time_limit": "terminal"})
        trainer = Trainer(config, "/nonexistent", progress=False)
        trainer.update(trainer.collect())
    assert seen == ["terminal", "terminal"]


def test_bad_time_limit_is_a_one_line_config_error():
    with pytest.raises(ConfigError, match="algo.time_limit: expected one of bootstrap, terminal, got 'cut'"):
        AlgoConfig(time_limit="cut")
    assert AlgoConfig().time_limit == "bootstrap"


# ----------------------------------------------------------------------------- encoder BatchNorm


def _bn_config(mode, **kw):
    from helpers import tiny_config

    config = tiny_config(**kw)
    return apply_overrides(config, {"model.encoder_batchnorm": mode})


def test_standard_batchnorm_equals_torch_batchnorm_in_train_and_eval():
    torch.manual_seed(0)
    ours, ref = EncoderBatchNorm(5, "standard"), torch.nn.BatchNorm1d(5)
    for _ in range(3):
        x = torch.randn(7, 5) * 3 + 1
        torch.testing.assert_close(ours(x), ref(x))
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    ours.eval(), ref.eval()
    x = torch.randn(4, 5)
    torch.testing.assert_close(ours(x), ref(x))  # running statistics in eval mode
    with frozen_running_stats(ours):
        ours.train()
        before = ours.running_mean.clone()
        ours(torch.randn(4, 5))
    assert torch.equal(ours.running_mean, before)


def test_train_mode_batchnorm_uses_batch_statistics_in_eval_too():
    bn = EncoderBatchNorm(3, "train").eval()
    x = torch.randn(6, 3) * 5 + 2
    y = bn(x)
    torch.testing.assert_close(y.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(y.var(0, unbiased=False), torch.ones(3), atol=1e-3, rtol=0)
    assert bn.running_mean is None and "running_mean" not in bn.state_dict()
    with pytest.raises(ValueError, match="at least 2 envs"):
        bn(x[:1])


def test_encoders_get_batchnorm_after_each_linear_and_none_by_default():
    from dpfrl.envs.mountain_hike import MountainHikeVecEnv

    env = MountainHikeVecEnv(num_envs=2, noise_length=3)
    plain = ActorCritic(env.single_observation_space, env.single_action_space, ModelConfig(kind="gru", hidden_size=8))
    assert not any(isinstance(m, EncoderBatchNorm) for m in plain.modules())
    model = ActorCritic(env.single_observation_space, env.single_action_space,
                        ModelConfig(kind="gru", hidden_size=8, encoder_batchnorm="train"))
    kinds = [type(m).__name__ for m in model.obs_encoder.net]
    assert kinds == ["Linear", "EncoderBatchNorm", "ReLU", "Linear", "EncoderBatchNorm", "ReLU"]
    assert isinstance(model.action_encoder.norm, EncoderBatchNorm) and model.action_encoder.norm.mode == "train"


@pytest.mark.parametrize("algo", ["a2c", "ppo"])
def test_running_stats_are_updated_by_acting_steps_only(tmp_path, algo):
    from dpfrl.training.trainer import Trainer

    trainer = Trainer(_bn_config("standard", algo=algo), tmp_path, progress=False)
    norms = [m for m in trainer.model.modules() if isinstance(m, EncoderBatchNorm)]
    assert len(norms) == 3
    rollout = trainer.collect()  # num_steps acting steps + the bootstrap step
    steps = rollout.rewards.shape[0]
    assert all(int(m.num_batches_tracked) == steps for m in norms)
    before = [m.running_mean.clone() for m in norms]
    trainer.update(rollout)  # re-runs (PPO) and the loss leave the running statistics alone
    assert all(int(m.num_batches_tracked) == steps for m in norms)
    assert all(torch.equal(m.running_mean, b) for m, b in zip(norms, before, strict=True))


def test_bootstrap_pass_uses_the_acting_batch_statistics(tmp_path):
    from dpfrl.training.trainer import Trainer

    trainer = Trainer(_bn_config("standard"), tmp_path, progress=False)
    rollout = trainer.collect()
    state = trainer.collector.state
    # the bootstrap value is the train-mode (batch statistics) value of the look-ahead step
    with torch.no_grad(), frozen_running_stats(trainer.model):
        noise = trainer.collector.pending_noise
        value = trainer.model.step(state.policy, state.obs, state.episode_start, noise).value
    torch.testing.assert_close(rollout.values[-1], value)


@pytest.mark.parametrize("mode", ["standard", "train"])
def test_eval_after_load_policy_uses_the_trained_mode_and_round_trips_running_stats(tmp_path, mode):
    from dpfrl.training.evaluation import evaluate, load_policy
    from dpfrl.training.trainer import Trainer

    trainer = Trainer(_bn_config(mode, total_steps=160), tmp_path / "run", progress=False)
    trainer.train()
    model, config, _ = load_policy(tmp_path / "run")
    assert not model.training
    for name, value in trainer.model.state_dict().items():
        assert torch.equal(model.state_dict()[name], value), name
    if mode == "standard":
        assert "obs_encoder.net.1.running_mean" in model.state_dict()
        assert int(model.obs_encoder.net[1].num_batches_tracked) > 0
    obs = torch.randn(4, 5) * 10
    eval_out = model.obs_encoder(obs)
    train_out = model.train().obs_encoder(obs)
    model.eval()
    if mode == "train":
        torch.testing.assert_close(eval_out, train_out)  # batch statistics in eval as in training
    else:
        assert not torch.allclose(eval_out, train_out)
        bn = model.obs_encoder.net[1]
        lin = model.obs_encoder.net[0](obs)
        expected = (lin - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias
        torch.testing.assert_close(model.obs_encoder.net[:2](obs), expected)
    result = evaluate(model, config, episodes=1)  # one episode: still >= 2 envs for batch statistics
    assert result["episodes"] == 1 and not model.training


def test_bad_encoder_batchnorm_and_init_are_one_line_config_errors():
    from helpers import tiny_config

    for key, value, allowed in (("encoder_batchnorm", "batch", "none, standard, train"), ("init", "xavier", "pytorch, authors")):
        with pytest.raises(ConfigError, match=f"model.{key}: expected one of {allowed}, got '{value}'") as err:
            apply_overrides(tiny_config(), {f"model.{key}": value})
        assert "\n" not in str(err.value)


# ----------------------------------------------------------------------------- the authors' PF-GRU cell


def test_authors_cell_matches_the_authors_formula_written_out():
    torch.manual_seed(1)
    b, k, h, d = 3, 4, 5, 6
    cell = make_transition("pfgru-authors", d, h, min_std=0.0, num_particles=k)
    assert isinstance(cell, AuthorsPFGRUCell) and isinstance(cell.x_proj, DeferredGradLinear)
    with torch.no_grad():
        cell.slot_norm.weight.copy_(torch.rand(k) + 0.5)
        cell.slot_norm.bias.copy_(torch.randn(k))
    hp, x, eps = torch.rand(b, k, h), torch.randn(b, d), torch.randn(b, k, h)
    out, std = cell(hp, x, noise=eps, return_std=True)
    # the code's layers: fc_z, fc_r on [h, x]; fc_n on [r * h, x] -> 2H = [mu, s]
    wx, bx = cell.x_proj.weight, cell.x_proj.bias
    wz = torch.cat([cell.h_proj.weight[:h], wx[:h]], 1)
    wr = torch.cat([cell.h_proj.weight[h:], wx[h:2 * h]], 1)
    wn = torch.cat([cell.n_proj.weight, wx[2 * h:]], 1)
    xs = x[:, None].expand(b, k, d)
    z = torch.sigmoid(torch.cat([hp, xs], -1) @ wz.T + bx[:h])
    r = torch.sigmoid(torch.cat([hp, xs], -1) @ wr.T + bx[h:2 * h])
    mu, s = (torch.cat([r * hp, xs], -1) @ wn.T + bx[2 * h:]).chunk(2, -1)
    n = mu + eps * F.softplus(s)
    mean = n.mean((0, 2), keepdim=True)
    var = n.var((0, 2), unbiased=False, keepdim=True)
    bn = (n - mean) / torch.sqrt(var + 1e-5) * cell.slot_norm.weight[None, :, None] + cell.slot_norm.bias[None, :, None]
    torch.testing.assert_close(out, (1 - z) * torch.relu(bn) + z * hp)
    torch.testing.assert_close(std, F.softplus(s))


def test_authors_cell_normalises_each_slot_with_batch_statistics_even_in_eval_and_stays_non_negative():
    torch.manual_seed(2)
    pf = ParticleFilter(BeliefConfig(hidden_size=8, num_particles=3, cell="pfgru-authors", num_mgf_features=4), 4, 2)
    pf.eval()
    captured = []
    pf.transition.slot_norm.register_forward_hook(lambda m, i, o: captured.append(o.detach()))
    belief = pf.initial_belief(5)
    for _ in range(4):
        belief, _ = pf.step(belief, torch.randn(5, 4) * 3, torch.randn(5, 2))
        assert belief.particles.shape == (5, 3, 8) and bool((belief.particles >= 0).all())
    pre = captured[-1]  # [B, K, H] before the ReLU, weight 1 and bias 0 at init
    torch.testing.assert_close(pre.mean((0, 2)), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(pre.var((0, 2), unbiased=False), torch.ones(3), atol=1e-3, rtol=0)
    assert "transition.slot_norm.running_mean" not in pf.state_dict()


def test_authors_cell_options_and_errors():
    assert BeliefConfig().cell == "pfgru"
    with pytest.raises(ValueError, match="model.belief.cell: expected one of pfgru, pflstm, pfgru-authors, got 'gru'"):
        BeliefConfig(cell="gru")
    with pytest.raises(ValueError, match="needs num_particles"):
        make_transition("pfgru-authors", 3, 4, 0.0)


# ----------------------------------------------------------------------------- the authors' init
def _hike_model(init, discrete=False, kind="dpfrl"):
    import gymnasium as gym

    obs = gym.spaces.Box(-1, 1, (40,), np.float32)
    act = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(-0.05, 0.05, (2,), np.float32)
    torch.manual_seed(0)
    return ActorCritic(obs, act, ModelConfig(kind=kind, hidden_size=128, action_encoding=64, init=init,
                                             belief=BeliefConfig(num_particles=2, num_mgf_features=256)))


def test_authors_init_kaiming_weights_zero_biases_and_small_gaussian_mean_layer():
    model = _hike_model("authors")
    linears = [(n, m) for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)]
    assert any(isinstance(m, DeferredGradLinear) for _, m in linears)
    for name, m in linears:
        if m.bias is not None:
            assert not m.bias.any(), name
        gain = 0.01 if name == "actor.2" else 1.0
        expected = gain * math.sqrt(2.0 / m.in_features)
        if m.weight.numel() >= 5000:  # enough weights for a tight estimate
            assert abs(float(m.weight.detach().std()) / expected - 1) < 0.05, name
    last = model.actor[-1].weight
    assert abs(float(last.detach().std()) / (0.01 * math.sqrt(2.0 / last.shape[1])) - 1) < 0.15
    assert not model.log_std.any()
    default = _hike_model("pytorch")
    assert float(default.critic[0].bias.detach().abs().sum()) > 0  # PyTorch's own init by default


def test_authors_init_leaves_recurrent_layers_and_discrete_heads_unscaled():
    gru = _hike_model("authors", kind="gru")
    bound = 1 / math.sqrt(128)
    assert float(gru.core.cell.weight_hh.detach().abs().max()) <= bound  # nn.GRUCell keeps PyTorch's uniform init
    logits = _hike_model("authors", discrete=True).actor[-1].weight
    assert abs(float(logits.detach().std()) / math.sqrt(2.0 / logits.shape[1]) - 1) < 0.2  # kaiming, not x 0.01


# ----------------------------------------------------------------------------- applicability and presets
def _resolve_with(preset, model, overrides):
    from dpfrl.experiments.models import check_options
    from dpfrl.experiments.presets import resolve

    base = resolve(preset, model)
    config = apply_overrides(base, overrides)
    check_options(base.model, config.model)
    return config


@pytest.mark.parametrize(("model", "override", "reason"), [
    ("gru", {"model.belief.cell": "pfgru-authors"}, "the belief options apply to the dpfrl models only"),
    ("dvrl", {"model.belief.cell": "pfgru-authors"}, "the belief options apply to the dpfrl models only"),
    ("dpfrl", {"model.belief.activation": "relu"}, "pfgru-authors has ReLU after its BatchNorm over particle slots"),
])
def test_options_the_model_does_not_use_are_errors(model, override, reason):
    with pytest.raises(ConfigError, match=reason) as err:
        _resolve_with("mountain-hike-l0-authors" if "model.belief.activation" in override else "mountain-hike-l0",
                      model, override)
    assert "\n" not in str(err.value)


def test_authors_presets_switch_on_every_authors_choice_and_are_listed():
    from dpfrl.experiments.presets import AUTHORS_CODE, get_preset, preset_names

    for l_value in (0, 50, 100):
        name = f"mountain-hike-l{l_value}-authors"
        assert name in preset_names()
        config, paper = get_preset(name), get_preset(f"mountain-hike-l{l_value}")
        assert config.env.options == {**paper.env.options, "noise_vector": "shared"}
        assert (config.model.encoder_batchnorm, config.model.init) == ("train", "authors")
        assert (config.model.belief.cell, config.model.belief.min_std) == ("pfgru-authors", 0.0)
        assert config.algo.time_limit == "terminal"
        # everything else is the paper preset's
        undo = {key: _get_default(paper, key) for key in AUTHORS_CODE if key != "env.options.noise_vector"}
        again = apply_overrides(config, undo)
        assert again.model == paper.model and again.algo == paper.algo
    assert (paper.model.encoder_batchnorm, paper.model.init, paper.algo.time_limit) == ("none", "pytorch", "bootstrap")
    assert paper.model.belief.cell == "pfgru" and "noise_vector" not in paper.env.options
    # the baselines keep the authors' encoders and training choices, with their own cores
    gru = _resolve_with("mountain-hike-l50-authors", "gru", {})
    assert gru.model.kind == "gru" and gru.model.encoder_batchnorm == "train" and gru.algo.time_limit == "terminal"


def _get_default(config, dotted):
    obj = config
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def test_authors_preset_trains_a_few_updates(tmp_path):
    from dpfrl.training.trainer import Trainer

    config = apply_overrides(_resolve_with("mountain-hike-l100-authors", "dpfrl", {}), {
        "algo.num_envs": 4, "model.hidden_size": 16, "model.belief.num_particles": 3, "model.belief.num_mgf_features": 8,
        "total_steps": 40, "log_interval": 20, "torch_threads": 1})
    trainer = Trainer(config, tmp_path, progress=False)
    for _ in range(2):
        terms = trainer.update(trainer.collect())
        assert math.isfinite(terms["loss"]) and terms["transition_std"] > 0
