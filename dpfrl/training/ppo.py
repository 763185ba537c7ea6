"""PPO update with GAE; minibatches are sets of env sequences, each re-run from the belief stored at its start.

The belief at the start of the rollout and the noise of every step are stored, so the first epoch's
ratios are exactly 1 and every minibatch recomputes its envs' beliefs faithfully. With
``algo.sequence_length`` L, each env's T steps are cut into T / L sequences, each re-run from the belief the
policy held before its first step (``Rollout.chunk_states``): the rollout is then seen as one of L steps and
B x T / L envs, and minibatches are drawn from those.
"""

from __future__ import annotations

import contextlib
import dataclasses

import torch

from dpfrl.belief.noise import StepNoise
from dpfrl.models.actor_critic import ActorCritic
from dpfrl.models.state import cat_envs, select_envs
from dpfrl.perf.precision import Precision
from dpfrl.training.algo_config import AlgoConfig
from dpfrl.training.losses import apply_gradients, auxiliary_terms, masked_mean
from dpfrl.training.returns import gae_advantages, valid_mask
from dpfrl.training.storage import Rollout

__all__ = ["ppo_update"]


def ppo_update(model: ActorCritic, optimizer, rollout: Rollout, cfg: AlgoConfig, generator,
               precision: Precision | None = None) -> dict[str, float]:
    """Epochs x minibatches of clipped-surrogate updates, forward passes under ``precision``'s autocast (fp32
    without one); returns the mean of the named terms."""
    autocast = precision.autocast if precision is not None else contextlib.nullcontext
    scaler = precision.scaler if precision is not None else None
    r = rollout
    advantages = gae_advantages(r.rewards, r.values, r.terminated, r.truncated, cfg.gamma, cfg.gae_lambda, cfg.time_limit)
    returns = advantages + r.values[:-1]
    mask = valid_mask(r.prev_done, r.terminated, r.truncated, dtype=r.values.dtype)
    if cfg.sequence_length and cfg.sequence_length < r.rewards.shape[0]:
        r, advantages, returns, mask = _as_sequences(r, cfg.sequence_length, advantages, returns, mask)
    totals: dict[str, float] = {}
    count = 0
    for _ in range(cfg.num_epochs):
        perm = torch.randperm(r.obs.shape[1], generator=generator, device=generator.device)
        for envs in perm.chunk(cfg.num_minibatches):
            with autocast():
                loss, terms = _minibatch_loss(model, r, envs, advantages, returns, mask, cfg)
            terms["grad_norm"] = apply_gradients(model, optimizer, loss, cfg.max_grad_norm, cfg.grad_clip, scaler)
            for k, v in terms.items():
                totals[k] = totals.get(k, 0.0) + v
            count += 1
    return {k: v / count for k, v in totals.items()}


def _chunks(x: torch.Tensor, length: int) -> torch.Tensor:
    """``[T, B, ...]`` as ``[L, C * B, ...]``: chunk c of env b becomes column ``c * B + b``."""
    t_len, b = x.shape[:2]
    chunks = t_len // length
    return x.reshape(chunks, length, b, *x.shape[2:]).transpose(0, 1).reshape(length, chunks * b, *x.shape[2:])


def _as_sequences(r: Rollout, length: int, *per_step: torch.Tensor) -> tuple:
    """The rollout's loss inputs cut into sequences of ``length`` steps (module docstring), and ``per_step``
    tensors ``[T, B]`` cut alike."""
    assert r.chunk_states is not None, "the collector records chunk states when algo.sequence_length is set"
    noise = None if r.noise is None else StepNoise(_chunks(r.noise.transition, length), _chunks(r.noise.uniforms, length))
    view = dataclasses.replace(r, start_state=cat_envs([r.start_state, *r.chunk_states]), obs=_chunks(r.obs, length),
                               actions=_chunks(r.actions, length), episode_starts=_chunks(r.episode_starts, length),
                               log_probs=_chunks(r.log_probs, length), noise=noise)
    return (view, *(_chunks(x, length) for x in per_step))


def _minibatch_loss(model, r: Rollout, envs, advantages, returns, mask, cfg: AlgoConfig):
    noise = r.noise.index_envs(envs) if r.noise is not None else None
    out = model.evaluate_sequence(
        select_envs(r.start_state, envs), r.obs[:, envs], r.actions[:, envs], r.episode_starts[:, envs], noise
    )
    m, adv = mask[:, envs], advantages[:, envs]
    if cfg.normalize_advantages:
        mean = masked_mean(adv, m)
        std = masked_mean((adv - mean).pow(2), m).sqrt()
        adv = (adv - mean) / (std + 1e-8)
    ratio = torch.exp(out["log_prob"] - r.log_probs[:, envs])
    surrogate = torch.min(ratio * adv, ratio.clamp(1 - cfg.clip_range, 1 + cfg.clip_range) * adv)
    policy_loss = -masked_mean(surrogate, m)
    value_loss = masked_mean((returns[:, envs] - out["value"]).pow(2), m)
    entropy = masked_mean(out["entropy"], m)
    loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
    extra = {}
    if "encoding_loss" in out:
        extra["encoding_loss"] = masked_mean(out["encoding_loss"], m)
        loss = loss + cfg.encoding_loss_coef * extra["encoding_loss"]
    aux_loss, aux_terms = auxiliary_terms(model, out, m)  # the contrastive loss on f_obs, when on
    if aux_loss is not None:
        loss = loss + aux_loss
        extra.update(aux_terms)
    clip_frac = masked_mean(((ratio - 1).abs() > cfg.clip_range).to(adv.dtype), m)
    terms = {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
             "clip_fraction": clip_frac, **extra}
    return loss, {k: float(v.detach()) for k, v in terms.items()}
