"""Training runs a user can trust: determinism, bitwise resume, exact recomputation, masking."""

import dataclasses
import json
import sys

import numpy as np
import pytest
import torch

from dpfrl.errors import NonFiniteError
from dpfrl.experiments.presets import resolve
from dpfrl.training.checkpoint import load_checkpoint
from dpfrl.training.config import TrainConfig, apply_overrides, config_from_dict
from dpfrl.training.evaluation import load_policy
from dpfrl.training.losses import apply_gradients
from dpfrl.training.trainer import Trainer
from tests.helpers import tiny_config

VOLATILE = ("fps", "time")


def metrics(run_dir):
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in m.items() if k not in VOLATILE} for m in lines]


def train(config, run_dir, resume=None):
    trainer = Trainer(config, run_dir, resume=resume, progress=False)
    return trainer, trainer.train()


@pytest.mark.parametrize("kind,algo", [("dpfrl", "a2c"), ("gru", "a2c"), ("dpfrl", "ppo")])
def test_same_seed_gives_identical_metrics(tmp_path, kind, algo):
    config = tiny_config(kind, algo)
    train(config, tmp_path / "a")
    train(config, tmp_path / "b")
    assert metrics(tmp_path / "a") == metrics(tmp_path / "b")
    assert len(metrics(tmp_path / "a")) == 5


@pytest.mark.parametrize("kind,algo,bptt,split", [("dpfrl", "a2c", 10, 400), ("gru", "a2c", 5, 400),
                                                  ("dpfrl", "ppo", 5, 384)])
def test_stopped_and_resumed_run_equals_uninterrupted(tmp_path, kind, algo, bptt, split):
    """Stop at a log boundary, resume from the checkpoint: metrics and weights equal a straight run."""
    train(tiny_config(kind, algo, bptt_steps=bptt, total_steps=2 * split), tmp_path / "full")
    train(tiny_config(kind, algo, bptt_steps=bptt, total_steps=split), tmp_path / "split")
    data = load_checkpoint(tmp_path / "split")
    saved = config_from_dict(TrainConfig, json.loads(data["config"]))
    assert saved.total_steps == split
    train(dataclasses.replace(saved, total_steps=2 * split), tmp_path / "split", resume=data)
    assert metrics(tmp_path / "split") == metrics(tmp_path / "full")
    a = torch.load(tmp_path / "full/checkpoints/last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "split/checkpoints/last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_stop_after_updates_and_request_stop_stop_as_an_interrupt(tmp_path):
    config = tiny_config()
    per_update = config.algo.num_envs * config.algo.num_steps
    trainer = Trainer(config, tmp_path / "a", progress=False)
    trainer.stop_after_updates = 3
    summary = trainer.train()
    assert (summary["status"], summary["updates"], summary["step"]) == ("interrupted", 3, 3 * per_update)
    assert load_checkpoint(tmp_path / "a")["step"] == 3 * per_update
    trainer = Trainer(config, tmp_path / "b", progress=False)
    trainer.request_stop()  # before the loop: the first update still runs, as after a Ctrl-C in it
    assert trainer.train()["updates"] == 1


def test_checkpoint_loads_weights_only_and_round_trip_gives_identical_actions(tmp_path):
    trainer, _ = train(tiny_config(), tmp_path / "run")
    data = torch.load(tmp_path / "run/checkpoints/last.pt", weights_only=True)
    assert {"model", "optimizer", "generator", "env_state", "policy_state", "step"} <= set(data)
    model, _, _ = load_policy(tmp_path / "run")
    obs = np.random.default_rng(0).normal(size=(4, 5)).astype(np.float32)
    starts = np.ones(4, bool)
    acts = []
    for m in (trainer.model, model):
        g = torch.Generator().manual_seed(7)
        a1, s = m.act(obs, None, starts, generator=g)
        a2, _ = m.act(obs, s, np.zeros(4, bool), generator=g)
        acts.append(np.concatenate([a1, a2]))
    np.testing.assert_array_equal(acts[0], acts[1])


@pytest.mark.parametrize("kind", ["dpfrl", "gru"])
def test_recomputation_reproduces_acting_policy_exactly(tmp_path, kind):
    trainer = Trainer(tiny_config(kind, "ppo"), tmp_path, progress=False)
    rollout = trainer.collect()
    out = trainer.model.evaluate_sequence(rollout.start_state, rollout.obs, rollout.actions,
                                          rollout.episode_starts, rollout.noise)
    torch.testing.assert_close(out["log_prob"], rollout.log_probs, rtol=0, atol=1e-6)
    torch.testing.assert_close(out["value"], rollout.values[:-1], rtol=0, atol=1e-6)


def test_episode_starts_and_autoreset_masking_on_cue_memory(tmp_path):
    """Episode starts fall exactly on cue observations; the step before them (autoreset) is masked."""
    from dpfrl.training.returns import valid_mask

    trainer = Trainer(tiny_config("ff", "ppo", env="cue-memory"), tmp_path, progress=False)
    for _ in range(3):
        r = trainer.collect()
        shows_cue = r.obs[..., :2].sum(-1) > 0
        assert torch.equal(r.episode_starts[1:], shows_cue[1:])
        mask = valid_mask(r.prev_done, r.terminated, r.truncated)
        # step t is an autoreset step iff step t+1 starts an episode
        assert torch.equal(mask[:-1] == 0, r.episode_starts[1:])
        assert torch.all(r.rewards[mask == 0] == 0)


def test_non_finite_loss_stops_before_the_step():
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.SGD(model.parameters(), lr=1.0)
    before = [p.clone() for p in model.parameters()]
    with pytest.raises(NonFiniteError, match="non-finite loss"):
        apply_gradients(model, opt, model(torch.tensor([[float("nan"), 0.0]])).sum(), 0.5)
    model.weight.register_hook(lambda grad: grad * float("inf"))
    with pytest.raises(NonFiniteError, match="gradient"):
        apply_gradients(model, opt, model(torch.tensor([[1.0, 2.0]])).sum(), 0.5)
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


def test_training_on_cuda_when_available(tmp_path):
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    _, summary = train(tiny_config(device="cuda"), tmp_path / "run")
    assert summary["step"] == 400


def test_validation_envs_are_logged_separately_and_resume_exactly(tmp_path):
    env = dataclasses.replace(tiny_config().env, validation_envs=2, validation_options={"noise_length": 3},
                              validation_steps_per_update=5)
    full = dataclasses.replace(tiny_config(total_steps=800), env=env)
    train(full, tmp_path / "full")
    lines = metrics(tmp_path / "full")
    assert "validation_return" in lines[-1] and lines[-1]["validation_return"] is not None
    train(dataclasses.replace(full, total_steps=400), tmp_path / "split")
    data = load_checkpoint(tmp_path / "split")
    train(full, tmp_path / "split", resume=data)
    assert metrics(tmp_path / "split") == lines


@pytest.mark.parametrize("kind", ["dpfrl", "gru"])
def test_fused_a2c_loss_equals_recomputed_loss(tmp_path, kind):
    from dpfrl.training.a2c import a2c_loss

    trainer = Trainer(tiny_config(kind), tmp_path, progress=False)
    assert trainer.collector.keep_graph
    rollout = trainer.collect()
    fused, fused_terms = a2c_loss(trainer.model, [rollout], trainer.config.algo, graph=rollout.graph)
    recomputed, terms = a2c_loss(trainer.model, [rollout], trainer.config.algo)
    assert fused_terms == pytest.approx(terms, rel=1e-6, abs=1e-6)
    fused.backward()
    grads = [p.grad.clone() for p in trainer.model.parameters() if p.grad is not None]
    trainer.model.zero_grad()
    recomputed.backward()
    for g, p in zip(grads, [p for p in trainer.model.parameters() if p.grad is not None], strict=True):
        torch.testing.assert_close(g, p.grad, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("belief", [{}, {"fobs_input": "obs_action"}, {"cell": "pflstm"}])
def test_deferred_gradients_equal_plain_gradients_for_the_whole_model(tmp_path, belief):
    """The batched gradients of the input projections (DeferredGradLinear) against plain nn.Linear ones, for
    the fused A2C loss of one rollout: every parameter, encoders included."""
    from dpfrl.perf.deferred_grad import DeferredGradLinear
    from dpfrl.training.a2c import a2c_loss

    grads = []
    for deferred in (True, False):  # two identically seeded trainers collect the same rollout
        config = tiny_config("dpfrl")
        config = dataclasses.replace(config, model=dataclasses.replace(
            config.model, belief=dataclasses.replace(config.model.belief, **belief)))
        trainer = Trainer(config, tmp_path / str(deferred), progress=False)
        layers = [m for m in trainer.model.modules() if isinstance(m, DeferredGradLinear)]
        assert layers
        for m in layers:
            m.deferred = deferred
        rollout = trainer.collect()
        loss, _ = a2c_loss(trainer.model, [rollout], trainer.config.algo, graph=rollout.graph)
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and "obs_encoder.net.0.weight" in grads[0]
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-5, atol=1e-7)


def test_episode_stats_keep_extra_episode_metrics_and_round_trip():
    from dpfrl.training.episode_stats import EpisodeStats

    stats = EpisodeStats(3, window=2)
    done = np.array([True, False, True])
    stats.add({"episode_done": done, "episode_return": np.array([1.0, 9.0, 3.0]),
               "episode_length": np.array([5, 0, 7]), "episode_success": np.array([1.0, 0.0, 0.0]),
               "episode_spl": np.array([0.5, 9.0, 0.0])})
    assert stats.mean_extras() == {"episode_spl": 0.25, "episode_success": 0.5}
    assert "episode_length" not in stats.mean_extras()
    stats.add({"episode_done": np.array([False, True, False]), "episode_return": np.zeros(3),
               "episode_length": np.zeros(3), "episode_success": np.ones(3), "episode_spl": np.ones(3)})
    assert stats.mean_extras(prefix="validation_") == {"validation_episode_spl": 0.5, "validation_episode_success": 0.5}
    copy = EpisodeStats(3, window=2)
    copy.load_state_dict(stats.state_dict())
    assert copy.mean_extras() == stats.mean_extras() and copy.score() == stats.score()


def test_finished_episodes_reads_the_ended_episodes_in_env_order():
    from dpfrl.training.episode_stats import finished_episodes

    ended = finished_episodes({"episode_done": np.array([False, True, True]), "episode_return": np.array([9.0, 2.0, -1.0]),
                               "episode_length": np.array([0, 4, 6]), "episode_spl": np.array([9.0, 0.5, 0.25])})
    assert len(ended) == 2 and ended.envs.tolist() == [1, 2] and ended.returns.tolist() == [2.0, -1.0]
    assert ended.returns.dtype == np.float64 and list(ended.metrics) == ["spl"]
    assert ended.metrics["spl"].tolist() == [0.5, 0.25]
    assert ended.return_of(2) == -1.0 and ended.return_of(0) is None
    for info in ({}, {"episode_done": np.zeros(3, bool), "episode_return": np.ones(3), "episode_spl": np.ones(3)}):
        none = finished_episodes(info)
        assert len(none) == 0 and none.returns.size == 0 and none.metrics == {} and none.return_of(0) is None


@pytest.mark.parametrize("kind", ["dpfrl", "gru", "dvrl"])
def test_pipelined_collection_equals_plain_collection(kind, tmp_path):
    """env_groups=2 overlaps one group's emulators with the other group's policy step. Without flicker the
    two groups play the same games as one env, so the rollouts (and the acting graph) equal the plain
    collection's, up to float rounding of the half-size batches; the update runs on them."""
    pytest.importorskip("ale_py")

    def rollouts(groups):
        config = apply_overrides(resolve("flickering-atari-Pong", kind), {
            "algo.num_envs": 4, "model.hidden_size": 16, "torch_threads": 1, "env.options.num_threads": 1,
            "env.options.flicker_prob": 0.0, "env.options.env_groups": groups, "precision": "fp32"})
        trainer = Trainer(config, tmp_path / f"{kind}-{groups}", progress=False)
        assert trainer.collector.pipelined == (groups > 1)
        out = []
        for _ in range(3):
            out.append(trainer.collect())
            graph = {k: v.detach().clone() for k, v in out[-1].graph.items()}
            trainer.update(out[-1])
            out[-1].graph = graph
        return out

    for plain, piped in zip(rollouts(1), rollouts(2), strict=True):
        for name in ("obs", "actions", "episode_starts", "rewards", "terminated", "truncated", "prev_done"):
            assert torch.equal(getattr(plain, name), getattr(piped, name)), name
        # DVRL's log-weights sum the log-likelihood of 84 x 84 pixels (~1e3-1e4): float32 rounding of the
        # half-size batches reaches ~1e-3 of the weights, hence of the ESS
        def close(name, a, b):
            rtol = 5e-3 if kind == "dvrl" and name == "ess" else 1e-5
            torch.testing.assert_close(a, b, rtol=rtol, atol=1e-5, msg=name)

        for name in ("values", "log_probs", "ess"):
            close(name, getattr(plain, name), getattr(piped, name))
        if plain.noise is not None:
            assert torch.equal(plain.noise.transition, piped.noise.transition)
        assert plain.graph.keys() == piped.graph.keys()
        for name in plain.graph:
            close(name, plain.graph[name], piped.graph[name])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_retain_freed_memory_stops_page_faults_of_repeated_large_allocations():
    import resource

    from dpfrl.perf.memory import retain_freed_memory

    assert retain_freed_memory()
    for _ in range(3):  # warm: the heap grows once
        torch.ones(4 << 20).sum()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):  # 16 MB each: without the settings, each one is a fresh mmap of 4,096 pages
        torch.ones(4 << 20).sum()
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < 1000


@pytest.mark.parametrize("critic_core", ["shared", "gru"])
def test_separate_clip_bounds_each_group_and_spares_the_policy(critic_core):
    """grad_clip='separate': the critic's own parameters and the rest are clipped to max_grad_norm each, so a
    large value gradient leaves the policy's (small) gradient as it is; 'global' scales both by one factor."""
    from dpfrl.envs.factory import make_vec_env
    from dpfrl.models.actor_critic import ActorCritic, ModelConfig

    env = make_vec_env("cue-memory", {"delay": 2}, 2, 0)
    obs = torch.as_tensor(env.reset(seed=0)[0])

    def grads(clip, max_norm):
        torch.manual_seed(0)
        model = ActorCritic(env.single_observation_space, env.single_action_space,
                            ModelConfig(kind="gru", hidden_size=8, action_encoding=4, obs_hidden=(8,),
                                        critic_core=critic_core))
        out = model.step(model.initial_state(2), obs, torch.ones(2, dtype=torch.bool))
        loss = 1e4 * out.value.square().sum() - 0.01 * out.dist.log_prob(torch.zeros(2, dtype=torch.long)).sum()
        norm = apply_gradients(model, torch.optim.SGD(model.parameters(), lr=0.0), loss, max_norm, clip)
        critic = {id(p) for p in model.critic_parameters()}
        split = ([p.grad for p in model.parameters() if id(p) not in critic and p.grad is not None],
                 [p.grad for p in model.parameters() if id(p) in critic])
        return norm, [torch.linalg.vector_norm(torch.cat([g.flatten() for g in part])) for part in split], split

    norm, (rest, critic), split = grads("separate", 0.5)
    raw_norm, (raw_rest, raw_critic), raw = grads("global", 1e12)  # no clipping
    assert norm == pytest.approx(raw_norm, rel=1e-5) and raw_critic > 1.0
    assert critic == pytest.approx(0.5, rel=1e-4)
    if critic_core == "gru":  # the rest holds the policy's gradient only: small, and not touched
        assert raw_rest < 0.5 and all(torch.equal(a, b) for a, b in zip(split[0], raw[0], strict=True))
    else:  # the shared core carries the value gradient too
        assert raw_rest > 0.5 and rest == pytest.approx(0.5, rel=1e-4)
    _, (rest_global, critic_global), _ = grads("global", 0.5)
    assert float(torch.linalg.vector_norm(torch.stack([rest_global, critic_global]))) == pytest.approx(0.5, rel=1e-4)
    assert float(rest_global / raw_rest) == pytest.approx(float(critic_global / raw_critic), rel=1e-4)
