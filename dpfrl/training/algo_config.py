"""The training algorithm's settings: :class:`AlgoConfig`.

A leaf of the training layer: it imports none of the code that uses it (the algorithms, their registry, the
trainer). Whether ``AlgoConfig.name`` names a registered algorithm is checked where the algorithm is looked up,
:func:`dpfrl.training.algorithms.get_algorithm` (called when a ``TrainConfig`` is built).
"""

from __future__ import annotations

from dataclasses import dataclass

from dpfrl.checks import check, check_choice, check_int, check_number
from dpfrl.training.losses import GRAD_CLIPS
from dpfrl.training.returns import TIME_LIMITS

__all__ = ["AlgoConfig"]


@dataclass(frozen=True)
class AlgoConfig:
    """Actor-critic training settings (defaults: the paper's A2C)."""

    name: str = "a2c"
    """'a2c' (paper) or 'ppo' (the paper's suggested improvement)."""
    num_envs: int = 16
    """Parallel environments."""
    num_steps: int = 5
    """Rollout length per env between updates (A2C 5; PPO typically 128)."""
    gamma: float = 0.99
    """Discount factor."""
    lr: float = 1e-4
    """Learning rate (paper: 1e-4 DPFRL and GRU, 2e-4 DVRL)."""
    lr_schedule: str = "constant"
    """'constant' or 'linear': ``lr * (1 - step / total_steps)`` before each update (CleanRL's ``anneal_lr``,
    rl-baselines3-zoo's ``lin_<lr>``). The schedule follows ``total_steps``: resuming with a larger one stretches
    the rest of it."""
    optimizer: str = "rmsprop"
    """'rmsprop' (paper; alpha and eps below) or 'adam'."""
    rms_alpha: float = 0.99
    """RMSprop smoothing constant."""
    eps: float = 1e-5
    """Optimizer epsilon."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip."""
    grad_clip: str = "global"
    """'global' (paper): clip the norm of all gradients together to max_grad_norm; 'separate': clip the critic's
    own parameters (its head, and its memory with model.critic_core='gru') and all the others each to
    max_grad_norm, so that a large value gradient does not shrink the policy's step (beyond the paper)."""
    value_coef: float = 0.5
    """lambda_V, weight of the value loss."""
    entropy_coef: float = 0.01
    """lambda_H, weight of the entropy bonus."""
    encoding_loss_coef: float = 0.1
    """lambda_E, weight of a model's encoding loss (DVRL's ELBO term; paper 0.1); unused by other models."""
    reward_scale: float = 1.0
    """Multiplies training rewards before returns (1 = paper). Scores always use the env's own returns."""
    normalize_reward: bool = False
    """Divide training rewards by the running standard deviation of each env's discounted return (gamma), clipped
    to [-10, 10], as Stable-Baselines3's VecNormalize does (off = paper). Applied after reward_scale."""
    bptt_steps: int = 5
    """A2C truncated-BPTT window in env steps (a multiple of num_steps): each update re-runs the last
    bptt_steps steps from the belief stored at the window start, with the stored noise. PPO always
    backpropagates through its whole rollout."""
    gae_lambda: float = 0.95
    """PPO: GAE lambda."""
    clip_range: float = 0.2
    """PPO: ratio clip."""
    clip_schedule: str = "constant"
    """PPO: 'constant' or 'linear': ``clip_range * (1 - step / total_steps)`` before each update, as the
    learning rate's schedule (rl-baselines3-zoo's ``clip_range: lin_0.2``)."""
    num_epochs: int = 4
    """PPO: epochs per rollout."""
    num_minibatches: int = 4
    """PPO: minibatches per epoch; each is a set of env sequences (whole rollouts, or ``sequence_length`` chunks)."""
    sequence_length: int = 0
    """PPO: cut each env's rollout into sequences of this many steps (a divisor of num_steps), each re-run from
    the belief the policy held at its first step during collection, so that long rollouts give many minibatches
    (as sb3-contrib's RecurrentPPO does with its batch size); 0 (default): whole rollouts, re-run from the
    rollout-start belief."""
    normalize_advantages: bool = True
    """PPO: normalise advantages per minibatch."""
    time_limit: str = "bootstrap"
    """What a time-limit truncation means to the returns (A2C n-step returns and PPO's GAE): 'bootstrap'
    (default) bootstraps from the critic's value of the final observation; 'terminal' treats it as a
    termination (the authors' code with its 75-step Mountain Hike limit)."""

    def __post_init__(self) -> None:
        check_choice("algo.grad_clip", self.grad_clip, GRAD_CLIPS)
        check_choice("algo.time_limit", self.time_limit, TIME_LIMITS)
        for name in ("lr_schedule", "clip_schedule"):
            check(getattr(self, name) in ("constant", "linear"),
                  f"algo.{name}: expected constant or linear, got {getattr(self, name)!r}")
        check(self.optimizer in ("rmsprop", "adam"), f"algo.optimizer: expected rmsprop or adam, got {self.optimizer!r}")
        for name in ("num_envs", "num_steps", "bptt_steps", "num_epochs", "num_minibatches"):
            check_int(f"algo.{name}", getattr(self, name), 1)
        check_int("algo.sequence_length", self.sequence_length, 0)
        for name in ("gamma", "gae_lambda"):
            check_number(f"algo.{name}", getattr(self, name), lambda v: 0.0 <= v <= 1.0, expected="a number in [0, 1]")
        check_number("algo.rms_alpha", self.rms_alpha, lambda v: 0.0 <= v < 1.0, expected="a number in [0, 1)")
        for name in ("lr", "eps", "max_grad_norm", "clip_range", "reward_scale"):
            check_number(f"algo.{name}", getattr(self, name), lambda v: v > 0, expected="a number finite and > 0")
        for name in ("value_coef", "entropy_coef", "encoding_loss_coef"):
            check_number(f"algo.{name}", getattr(self, name), lambda v: v >= 0, expected="a number finite and >= 0")
        check(self.name != "a2c" or self.bptt_steps % self.num_steps == 0,
              f"algo.bptt_steps: expected a multiple of num_steps={self.num_steps}, got {self.bptt_steps}")
        check(self.sequence_length == 0 or self.name == "ppo",
              f"algo.sequence_length={self.sequence_length} applies to PPO only; set it to 0 for {self.name!r}")
        check(self.sequence_length == 0 or self.num_steps % self.sequence_length == 0,
              f"algo.sequence_length: expected a divisor of num_steps={self.num_steps}, got {self.sequence_length}")
        check(self.num_sequences % self.num_minibatches == 0 or self.name != "ppo",
              f"algo.num_minibatches: must divide the {self.num_sequences} sequences of a rollout "
              f"(num_envs={self.num_envs}{self._chunks_text}), got {self.num_minibatches}")

    @property
    def num_sequences(self) -> int:
        """PPO: sequences per rollout (envs x chunks of ``sequence_length`` steps)."""
        return self.num_envs * (self.num_steps // self.sequence_length if self.sequence_length else 1)

    @property
    def _chunks_text(self) -> str:
        if not self.sequence_length:
            return ""
        return f" x {self.num_steps // self.sequence_length} chunks of sequence_length={self.sequence_length}"

    @property
    def window_rollouts(self) -> int:
        return self.bptt_steps // self.num_steps
