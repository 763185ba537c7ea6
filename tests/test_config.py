"""Config validation and overrides: one clear error per bad key or value."""

import dataclasses

import pytest

from dpfrl.errors import ConfigError
from dpfrl.experiments.presets import get_preset, preset_names, resolve
from dpfrl.training.config import TrainConfig, apply_overrides, config_from_dict, parse_override_flags


def test_presets_have_paper_settings():
    for length in (0, 50, 100):
        c = get_preset(f"mountain-hike-l{length}")
        assert c.env.options["noise_length"] == length
        assert (c.model.hidden_size, c.model.belief.num_particles, c.model.belief.alpha) == (128, 30, 0.9)
        assert (c.model.action_encoding, c.model.obs_hidden) == (64, (64, 64))
        a = c.algo
        assert (a.name, a.num_envs, a.num_steps, a.lr, a.rms_alpha, a.eps, a.max_grad_norm) == (
            "a2c", 16, 5, 1e-4, 0.99, 1e-5, 0.5)
        assert (a.value_coef, a.entropy_coef, a.gamma, c.total_steps) == (0.5, 0.01, 0.99, 25_000_000)
    assert "cue-memory" in preset_names()


def test_overrides_round_trip_and_types():
    c = apply_overrides(get_preset("mountain-hike-l0"), parse_override_flags([
        "algo.lr=3e-4", "model.belief.num_particles=10", "model.obs_hidden=[32, 32]", "env.options.noise_length=7",
        "model.belief.resample=false"]))
    assert c.algo.lr == 3e-4 and c.model.belief.num_particles == 10 and c.model.obs_hidden == (32, 32)
    assert c.env.options["noise_length"] == 7 and c.model.belief.resample is False
    assert config_from_dict(TrainConfig, c.to_dict()) == c


@pytest.mark.parametrize("override,needle", [
    ("algo.nope=1", "unknown config key"),
    ("nope.lr=1", "unknown config key"),
    ("algo.lr=fast", "algo.lr"),
    ("algo.num_envs=2.5", "algo.num_envs"),
    ("algo.gamma=1.5", "algo.gamma"),
    ("model.kind=qrnn", "model.kind: expected one of"),
    ("model.belief.num_particles=0", "num_particles"),
    ("model.belief.summary=max", "summary"),
    ("algo.bptt_steps=7", "bptt_steps"),
    ("model.belief.hidden_size=8", "model.hidden_size"),
    ("model.belief.resample=1", "true or false"),
    ('algo.clip_schedule="cosine"', "algo.clip_schedule: expected constant or linear"),
    ("model.belief.fobs_hidden=-1", "model.belief.fobs_hidden"),
    ('model.critic_core="lstm"', "model.critic_core: expected one of shared, gru"),
    ('algo.grad_clip="actor"', "algo.grad_clip: expected one of global, separate"),
])
def test_bad_overrides(override, needle):
    with pytest.raises(ConfigError, match=needle):
        apply_overrides(get_preset("mountain-hike-l0"), parse_override_flags([override]))


def test_typed_overrides_take_python_values_and_later_keys_win():
    base = get_preset("mountain-hike-l0")
    c = apply_overrides(base, {"algo.lr": 3e-4, "model.obs_hidden": [32, 32], "env.options": {"noise_length": 7},
                               "env.options.obs_noise_std": 0.2})
    assert c.algo.lr == 3e-4 and c.model.obs_hidden == (32, 32)
    assert c.env.options == {"noise_length": 7, "obs_noise_std": 0.2}
    assert c == apply_overrides(base, parse_override_flags(["algo.lr=3e-4", "model.obs_hidden=[32, 32]",
                                                            'env.options={"noise_length": 7}',
                                                            "env.options.obs_noise_std=0.2"]))
    wrappers = [{"name": "flicker", "p": 0.5}]
    c = apply_overrides(get_preset("generic"), {"env.wrappers": wrappers})
    wrappers[0]["p"] = 0.9  # the config holds its own copy
    assert c.env.wrappers == ({"name": "flicker", "p": 0.5},)
    for bad, needle in (({"algo.nope": 1}, r"^unknown config key 'algo.nope'; see `dpfrl train --print-config`"),
                        ({"model.belief.hidden_size": 8}, "^model.belief.hidden_size is set by model.hidden_size"),
                        ({"algo.lr": "fast"}, r"^algo.lr: expected a number, got 'fast'$"),
                        ({"algo.num_envs": 2.5}, r"^algo.num_envs: expected an integer, got 2.5$")):
        with pytest.raises(ConfigError, match=needle) as err:
            apply_overrides(base, bad)
        assert "\n" not in str(err.value)


def test_parse_override_flags_reads_json_then_booleans_then_text():
    assert parse_override_flags(["algo.lr=3e-4", "model.obs_hidden=[32, 32]", 'env.options={"a": 1}',
                                 "model.belief.resample=False", "algo.name=ppo", 'model.kind="gru"',
                                 " seed =3", "device="]) == {
        "algo.lr": 3e-4, "model.obs_hidden": [32, 32], "env.options": {"a": 1}, "model.belief.resample": False,
        "algo.name": "ppo", "model.kind": "gru", "seed": 3, "device": ""}
    # a key given again takes its later value and its later place, so the flags apply in turn
    flags = parse_override_flags(['env.options.a=1', 'env.options={"b": 2}', "env.options.a=3"])
    assert list(flags) == ["env.options", "env.options.a"] and flags["env.options.a"] == 3
    c = apply_overrides(get_preset("mountain-hike-l0"), flags)
    assert c.env.options == {"b": 2, "a": 3}
    with pytest.raises(ConfigError, match=r"^override 'algo.lr': expected KEY=VALUE, e.g. algo.lr=3e-4$"):
        parse_override_flags(["algo.lr"])


def test_resolve_switches_model_and_algo():
    c = resolve("mountain-hike-l0", "gru", "ppo")
    assert c.model.kind == "gru" and c.algo.name == "ppo" and c.algo.num_steps == 64
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve("nope")


def test_configs_are_leaves_checked_at_registry_lookup():
    from dpfrl.models import actor_critic, config, dvrl
    from dpfrl.training import algo_config
    from dpfrl.training import config as train_config
    from dpfrl.training.algorithms import ALGORITHMS

    assert actor_critic.ModelConfig is config.ModelConfig and dvrl.DVRLConfig is config.DVRLConfig
    assert train_config.AlgoConfig is algo_config.AlgoConfig
    assert ALGORITHMS["ppo"].defaults["num_steps"] == 64 and ALGORITHMS["a2c"].defaults == {}
    model, algo = config.ModelConfig(kind="qrnn"), algo_config.AlgoConfig(name="dqn")  # no registry in the configs
    with pytest.raises(ConfigError, match=r"^model.kind: expected one of dpfrl, gru, lstm, ff, dvrl, got 'qrnn'$"):
        TrainConfig(model=model)
    with pytest.raises(ConfigError, match=r"^algo.name: expected one of a2c, ppo, got 'dqn'$"):
        TrainConfig(algo=algo)


def test_belief_hidden_size_is_the_model_hidden_size_in_the_config_itself():
    from dpfrl.models.config import ModelConfig

    model = ModelConfig(hidden_size=32)
    assert model.belief.hidden_size == 32  # what --print-config and config.json show is what is built
    assert dataclasses.replace(model, hidden_size=48).belief.hidden_size == 48
