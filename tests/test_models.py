"""The paper's baselines and ablations as named configurations (dpfrl.models): listing, applicability
checks, the generative observation model, and a train/save/load run of every model on both domains."""

import dataclasses
import importlib.util
import json

import numpy as np
import pytest
import torch
from torch.distributions import Normal

from dpfrl.belief.compatibility import GenerativeCompatibility
from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter
from dpfrl.belief.particles import ParticleBelief, normalise_log_weights
from dpfrl.envs.factory import make_vec_env
from dpfrl.errors import ConfigError
from dpfrl.experiments.cli import main
from dpfrl.experiments.models import MODELS, apply_model, check_options
from dpfrl.experiments.presets import get_preset, resolve
from dpfrl.models.actor_critic import ActorCritic
from dpfrl.training.config import TrainConfig, apply_overrides, config_from_dict
from dpfrl.training.evaluation import load_policy
from dpfrl.training.trainer import Trainer
from tests.helpers import tiny_config

torch.set_num_threads(1)

NAMES = ["dpfrl", "gru", "lstm", "ff", "dvrl", "dpfrl-generative", "dpfrl-p1", "dpfrl-mean", "dpfrl-grumerge",
         "dpfrl-pflstm"]
HAS_ALE = importlib.util.find_spec("ale_py") is not None
CLI_TINY = ["--set", "model.hidden_size=8", "--set", "model.action_encoding=4", "--set", "model.obs_hidden=[8]",
            "--set", "algo.num_envs=2", "--print-config"]


def run_cli(*args):
    return main([str(a) for a in args])


# ----- the registry and the CLI -----
def test_models_command_lists_every_model_one_line_each(capsys):
    assert run_cli("models") == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(MODELS) and sorted(MODELS) == sorted(NAMES)
    assert all(len(line.split(maxsplit=1)) == 2 for line in lines)  # every name has a description


def test_unknown_model_lists_the_known_ones(tmp_path, capsys):
    assert run_cli("train", "--preset", "mountain-hike-l0", "--model", "qrnn", "--run-dir", tmp_path / "run") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "unknown model 'qrnn'" in err
    assert all(name in err for name in NAMES)
    with pytest.raises(ConfigError, match="known models"):
        resolve("mountain-hike-l0", "DPFRL")


def test_models_are_configurations_of_the_shared_parts():
    base = get_preset("mountain-hike-l0")
    m = {name: resolve("mountain-hike-l0", name) for name in NAMES}
    assert m["dpfrl"] == base
    for name, change in [("dpfrl-p1", {"num_particles": 1}), ("dpfrl-mean", {"summary": "mean"}),
                         ("dpfrl-grumerge", {"summary": "gru"}), ("dpfrl-generative", {"compatibility": "generative"})]:
        assert m[name].model == dataclasses.replace(base.model, belief=dataclasses.replace(base.model.belief, **change))
        assert m[name].algo == base.algo
    for name in ("gru", "ff", "dvrl"):
        assert m[name].model.kind == name and m[name].model.belief == BeliefConfig(hidden_size=m[name].model.hidden_size)
        assert dataclasses.replace(m[name].model, kind="dpfrl", belief=base.model.belief, dvrl=base.model.dvrl) == base.model
    # DVRL: the preset's K (paper: same K as DPFRL), its A2C learning rate 2e-4 (paper appendix)
    assert m["dvrl"].model.dvrl.num_particles == 30 and m["dvrl"].algo.lr == 2e-4
    assert dataclasses.replace(m["dvrl"].algo, lr=base.algo.lr) == base.algo
    assert resolve("flickering-atari-Pong", "dvrl").model.dvrl.num_particles == 15
    assert resolve("mountain-hike-l0", "dvrl", "ppo").algo.lr == 3e-4  # the A2C rate is not forced on PPO
    assert resolve("cue-memory", "dvrl").algo.lr == get_preset("cue-memory").algo.lr


@pytest.mark.parametrize("model,override,needle", [
    ("gru", "model.belief.alpha=0.3", "model.belief.alpha"),
    ("ff", "model.belief.num_particles=4", "model.belief.num_particles"),
    ("dvrl", "model.belief.num_particles=4", "dpfrl models only"),
    ("dpfrl", "model.dvrl.z_size=8", "model.dvrl.z_size"),
    ("dpfrl-mean", "model.belief.num_mgf_features=8", "summary 'mgf' only"),
    ("dpfrl-grumerge", "model.belief.mgf_activation=relu", "summary 'mgf' only"),
    ("dpfrl", "model.belief.mgf_batchnorm=true", "mgf_activation 'relu' only"),
    ("dpfrl-generative", "model.belief.fobs_input=obs_action", "discriminative"),
    ("dpfrl-generative", "model.belief.fobs_hidden=16", "discriminative"),
    ("ff", "model.action_encoding=16", "previous action"),
])
def test_an_option_the_model_does_not_use_is_a_one_line_error(tmp_path, capsys, model, override, needle):
    run_dir = tmp_path / "run"
    assert run_cli("train", "--preset", "mountain-hike-l0", "--model", model, "--set", override, "--run-dir", run_dir) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "does not apply" in err, err
    assert not run_dir.exists()


def test_alpha_without_resampling_is_an_error_only_when_set():
    base = resolve("mountain-hike-l0", "dpfrl")  # the preset's alpha is 0.9, not the default
    check_options(base.model, apply_overrides(base, {"model.belief.resample": False}).model)
    with pytest.raises(ConfigError, match="alpha"):
        check_options(base.model, apply_overrides(base, {"model.belief.resample": False, "model.belief.alpha": 0.3}).model)


OPTIONS = {  # belief options: MGF activation, resampling, alpha, PF-LSTM
    "mgf-relu": ["model.belief.mgf_activation=relu", "model.belief.mgf_batchnorm=true"],
    "mgf-value": ["model.belief.mgf_output=value"],
    "no-resampling": ["model.belief.resample=false"],
    "alpha": ["model.belief.alpha=0.3"],
    "pflstm": ["model.belief.cell=pflstm"],
    "relu-cell": ["model.belief.activation=relu"],
}


@pytest.mark.parametrize("name", ["dpfrl", "dpfrl-generative", "dpfrl-p1", "dpfrl-mean", "dpfrl-grumerge"])
def test_belief_options_work_with_set_for_the_dpfrl_models(name, capsys):
    env = make_vec_env("mountain-hike", {"noise_length": 3}, 2, 0)
    try:
        for key, sets in OPTIONS.items():
            if name in ("dpfrl-mean", "dpfrl-grumerge") and key.startswith("mgf"):
                continue  # not an MGF summary: an error, tested above
            args = [a for s in sets for a in ("--set", s)]
            assert run_cli("train", "--preset", "mountain-hike-l0", "--model", name, *CLI_TINY, *args) == 0, key
            config = config_from_dict(TrainConfig, json.loads(capsys.readouterr().out))
            for s in sets:
                field, value = s.split("=")[0].split(".")[-1], s.split("=")[1]
                assert str(getattr(config.model.belief, field)).lower() == value, (key, s)
            model = ActorCritic(env.single_observation_space, env.single_action_space, config.model)
            obs, _ = env.reset(seed=0)
            _, state = model.act(obs, None, np.ones(2, bool), generator=torch.Generator().manual_seed(0))
            actions, _ = model.act(obs, state, np.zeros(2, bool), generator=torch.Generator().manual_seed(1))
            assert np.isfinite(actions).all(), key
    finally:
        env.close()


# ----- the generative observation model -----
@pytest.mark.parametrize("shape", [(3,), (1, 84, 84)])
def test_generative_compatibility_adds_a_gaussian_log_density_of_the_raw_observation(shape):
    torch.manual_seed(0)
    b, k, h = 2, 3, 5
    comp = GenerativeCompatibility(h, shape, decoder_hidden=(6,)).double()
    hidden = torch.randn(b, k, h, dtype=torch.float64)
    prev = torch.log_softmax(torch.randn(b, k, dtype=torch.float64), -1)
    if len(shape) == 3:
        obs = torch.randint(0, 256, (b, *shape), dtype=torch.uint8)
        scaled = obs.double() / 255.0
    else:
        obs = scaled = torch.randn(b, *shape, dtype=torch.float64)
    mean, var = comp.decoder(hidden)
    assert mean.shape == var.shape == (b, k, *shape) and bool((var > 0).all())
    dims = tuple(range(2, 2 + len(shape)))
    expected = normalise_log_weights(prev + Normal(mean, var.sqrt()).log_prob(scaled[:, None]).sum(dims))
    out = comp(ParticleBelief(hidden, prev), hidden, None, obs)
    torch.testing.assert_close(out.log_weights, expected)
    with pytest.raises(ValueError, match="raw observation"):
        comp(ParticleBelief(hidden, prev), hidden, None, None)


def test_generative_filter_has_no_f_obs_and_needs_the_observation():
    config = BeliefConfig(hidden_size=6, num_particles=3, num_mgf_features=4, compatibility="generative")
    pf = ParticleFilter(config, 4, 2, obs_shape=(3,), decoder_hidden=(5,))
    assert isinstance(pf.compatibility, GenerativeCompatibility)
    with pytest.raises(ValueError, match="raw observation"):
        pf.step(pf.initial_belief(2), torch.randn(2, 4), torch.randn(2, 2))
    belief, features = pf.step(pf.initial_belief(2), torch.randn(2, 4), torch.randn(2, 2), obs=torch.randn(2, 3))
    assert features.shape == (2, pf.feature_size) and torch.allclose(belief.log_weights.logsumexp(-1), torch.zeros(2))
    with pytest.raises(ValueError, match="obs_shape"):
        ParticleFilter(config, 4, 2)


# ----- every model trains, saves and loads on both domains -----
def small_config(name: str, env: str) -> TrainConfig:
    if env == "mountain-hike":
        config = tiny_config(total_steps=200, log_interval=100, checkpoint_interval=200)
    else:
        config = apply_overrides(get_preset("flickering-atari-Pong"), {
            "model.hidden_size": 16, "model.action_encoding": 8, "model.belief.num_particles": 3,
            "model.belief.num_mgf_features": 8, "algo.num_envs": 2, "total_steps": 100, "log_interval": 50,
            "checkpoint_interval": 100, "torch_threads": 1, "env.options.num_threads": 1})
    return apply_model(config, name)


@pytest.mark.parametrize("env", ["mountain-hike", pytest.param("pong", marks=pytest.mark.skipif(
    not HAS_ALE, reason="needs ale-py (the atari extra)"))])
@pytest.mark.parametrize("name", NAMES)
def test_every_model_trains_and_round_trips_through_a_checkpoint(tmp_path, name, env):
    config = small_config(name, env)
    trainer = Trainer(config, tmp_path / "run", progress=False)
    summary = trainer.train()
    assert summary["status"] == "finished" and summary["step"] == config.total_steps
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(line["loss"]) for line in lines)
    assert ("encoding_loss" in lines[-1]) == (name == "dvrl")
    model, saved, _ = load_policy(tmp_path / "run")
    assert saved.model == config.model
    space = trainer.env.single_observation_space
    n = config.algo.num_envs
    rng = np.random.default_rng(0)
    if space.dtype == np.uint8:
        obs = [rng.integers(0, 256, (n, *space.shape), dtype=np.uint8) for _ in range(2)]
    else:
        obs = [rng.normal(size=(n, *space.shape)).astype(np.float32) for _ in range(2)]
    acts = []
    for m in (trainer.model, model):
        g = torch.Generator().manual_seed(7)
        a1, s = m.act(obs[0], None, np.ones(n, bool), generator=g)
        a2, _ = m.act(obs[1], s, np.zeros(n, bool), generator=g)
        acts.append(np.concatenate([a1, a2]))
    np.testing.assert_array_equal(acts[0], acts[1])
    trainer.env.close()


@pytest.mark.parametrize("preset", ["mountain-hike-l0", "flickering-atari-Pong", "cue-memory"])
def test_every_named_model_is_named_back_from_its_config(preset) -> None:
    from dpfrl.experiments.models import MODELS, name_of
    from dpfrl.experiments.presets import resolve
    from dpfrl.experiments.report import model_name

    for name in MODELS:
        config = resolve(preset, name)
        assert name_of(config.model) == name
        assert model_name(config.to_dict()["model"]) == name
