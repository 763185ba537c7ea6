"""Belief diagnostics of the particle cores: computed from the step's own tensors, reported by collection,
training metrics and evaluation."""

import math

import pytest
import torch
from helpers import tiny_config

from dpfrl.belief.noise import StepNoise
from dpfrl.belief.particle_filter import DIAGNOSTICS, BeliefConfig, ParticleFilter
from dpfrl.belief.particles import effective_sample_size, soft_resample
from dpfrl.models.actor_critic import ModelConfig
from dpfrl.training.config import apply_overrides


@pytest.mark.parametrize("cell", ["pfgru", "pflstm", "pfgru-authors"])
def test_diagnostics_equal_a_direct_computation_from_particles_and_weights(cell):
    torch.manual_seed(0)
    b, k, h = 3, 5, 6
    pf = ParticleFilter(BeliefConfig(hidden_size=h, num_particles=k, cell=cell, num_mgf_features=4, alpha=0.7), 4, 2)
    belief = pf.initial_belief(b)
    for _ in range(2):  # a belief whose particles and weights differ
        belief, _ = pf.step(belief, torch.randn(b, 4), torch.randn(b, 2))
    obs_code, act_code = torch.randn(b, 4), torch.randn(b, 2)
    noise = pf.draw_noise(b, belief.particles)
    new, features, diag, _ = pf.step_with_aux(belief, obs_code, act_code, noise=noise)
    assert set(diag) == set(DIAGNOSTICS) and all(v.shape == (b,) and not v.requires_grad for v in diag.values())

    # direct computation: transition, then f_obs, by hand
    x = torch.cat([obs_code, act_code], dim=-1)
    particles, std = pf.transition(belief.particles, x, noise=noise.transition, return_std=True)
    hid = pf.transition.hidden(particles)
    log_f = pf.compatibility.log_compatibility(hid, obs_code)
    log_w = torch.log_softmax(belief.log_weights + log_f, dim=-1)
    w = log_w.exp()
    torch.testing.assert_close(diag["ess_before_resampling"], 1.0 / (w * w).sum(-1))
    spread = torch.stack([torch.stack([hid[i, :, j].std(unbiased=False) for j in range(h)]).mean() for i in range(b)])
    torch.testing.assert_close(diag["particle_spread"], spread)
    torch.testing.assert_close(diag["transition_std"], std.mean((1, 2)))
    centred = log_f - log_f.mean(-1, keepdim=True)
    torch.testing.assert_close(diag["logweight_spread"], centred.pow(2).mean(-1).sqrt())
    # the step itself is unchanged: same belief and features as step()
    again, feat2 = pf.step(belief, obs_code, act_code, noise=noise)
    torch.testing.assert_close(again.particles, new.particles)
    torch.testing.assert_close(feat2, features)
    # and `ess` stays the ESS after resampling
    resampled = soft_resample(type(belief)(particles, log_w), 0.7, uniforms=noise.uniforms)
    torch.testing.assert_close(effective_sample_size(resampled.log_weights), new.effective_sample_size())


def test_gru_and_ff_have_no_diagnostics_and_dvrl_has_them():
    from dpfrl.envs.mountain_hike import MountainHikeVecEnv
    from dpfrl.models.actor_critic import ActorCritic

    env = MountainHikeVecEnv(num_envs=3, noise_length=2)
    obs = torch.as_tensor(env.reset(seed=0)[0])
    for kind in ("gru", "ff", "dvrl", "dpfrl"):
        model = ActorCritic(env.single_observation_space, env.single_action_space,
                            ModelConfig(kind=kind, hidden_size=8, action_encoding=4, obs_hidden=(8,),
                                        belief=BeliefConfig(num_particles=3, num_mgf_features=4)))
        state = model.initial_state(3)
        out = model.step(state, obs, torch.ones(3, dtype=torch.bool), model.draw_noise(3, None))
        if kind in ("gru", "ff"):
            assert out.diagnostics is None
        else:
            assert set(out.diagnostics) == set(DIAGNOSTICS)
            assert all(torch.isfinite(v).all() for v in out.diagnostics.values())
            if kind == "dvrl":
                torch.testing.assert_close(out.diagnostics["ess_before_resampling"], out.ess)
            else:  # the transition noise has already spread the particles, so f_obs weighs them differently
                assert float(out.diagnostics["logweight_spread"].min()) > 0


@pytest.mark.parametrize("kind", ["dpfrl", "dvrl", "gru"])
def test_training_metrics_and_eval_report_the_diagnostics(tmp_path, kind):
    import json

    from dpfrl.training.evaluation import evaluate, load_policy
    from dpfrl.training.trainer import Trainer

    config = tiny_config(kind, total_steps=80, log_interval=40)
    if kind == "dvrl":
        config = apply_overrides(config, {"model.dvrl.num_particles": 3})
    trainer = Trainer(config, tmp_path / "run", progress=False)
    rollout = trainer.collect()
    if kind == "gru":
        assert rollout.diagnostics is None
    else:
        assert all(v.shape == (5, 4) for v in rollout.diagnostics.values())
        means = rollout.mean_diagnostics()
        for name in DIAGNOSTICS:
            assert math.isclose(means[name], float(rollout.diagnostics[name].mean()), rel_tol=1e-6)
    trainer = Trainer(config, tmp_path / "run", progress=False)
    trainer.train()
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 2 and "ess" in lines[0]
    model, cfg, _ = load_policy(tmp_path / "run")
    result = evaluate(model, cfg, episodes=2, num_envs=2)
    for name in DIAGNOSTICS:
        assert (name in lines[0]) == (kind != "gru")
        assert (f"mean_{name}" in result) == (kind != "gru")
        if kind != "gru":
            assert math.isfinite(lines[0][name]) and math.isfinite(result[f"mean_{name}"])
    if kind == "dpfrl":
        assert 1.0 <= lines[0]["ess_before_resampling"] <= 4.0 and lines[0]["transition_std"] > 0


def test_stored_noise_is_still_a_step_noise():
    pf = ParticleFilter(BeliefConfig(hidden_size=4, num_particles=2, num_mgf_features=2), 3, 2)
    assert isinstance(pf.draw_noise(2, torch.zeros(1)), StepNoise)


def test_report_plots_the_logged_belief_metrics(tmp_path):
    import json

    from dpfrl.experiments.presets import get_preset
    from dpfrl.experiments.report import BELIEF_METRICS, write_report

    for seed, model in ((0, "dpfrl"), (1, "dpfrl"), (0, "gru")):
        path = tmp_path / "runs" / f"{model}-{seed}"
        path.mkdir(parents=True)
        config = get_preset("mountain-hike-l0").to_dict()
        config["seed"] = seed
        if model == "gru":
            config["model"]["kind"] = "gru"
        (path / "config.json").write_text(json.dumps({"preset": "mountain-hike-l0", **config}))
        rows = [{"step": 1000 * (i + 1), "score": -100.0, "episode_return": -100.0,
                 **({name: 0.5 + i for name in BELIEF_METRICS} if model == "dpfrl" else {})} for i in range(3)]
        (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    written = write_report([tmp_path / "runs"], tmp_path / "out")
    assert tmp_path / "out" / "curves" / "mountain-hike-l0_belief.png" in written
    assert (tmp_path / "out" / "curves" / "mountain-hike-l0_belief.svg").exists()
