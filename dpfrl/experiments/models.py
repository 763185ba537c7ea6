"""The paper's models, baselines and ablations as named configurations of the shared parts.

``--model NAME`` picks one (``dpfrl models`` lists them). Each entry is a description, a transform of the
preset's ``ModelConfig`` and optional per-algorithm settings (DVRL's A2C learning rate, paper Appendix):

======================  =====================================================================
dpfrl                   the paper's DPFRL (the preset's belief as it is)
gru                     GRU policy baseline
lstm                    LSTM policy (the recurrent peers' core)
ff                      memoryless feed-forward policy
dvrl                    DVRL (Igl et al. 2018), ``kind="dvrl"``; A2C lr 2e-4
dpfrl-generative        ``belief.compatibility = "generative"``
dpfrl-p1                ``belief.num_particles = 1``
dpfrl-mean              ``belief.summary = "mean"``
dpfrl-grumerge          ``belief.summary = "gru"``
dpfrl-pflstm            ``belief.cell = "pflstm"`` (a variant: PF-LSTM particles)
======================  =====================================================================

The ablations keep ``kind="dpfrl"`` and change only the belief config. Models without a particle-filter
belief get the default ``BeliefConfig`` (DVRL takes the preset's K into ``model.dvrl.num_particles`` first),
so a saved config never shows settings the model does not use.

**Options that do not apply are errors.** :func:`inapplicable_options` names the model options a config
does not use, as each core class declares them beside its code (``Core.unused_options``: the belief options
for gru/lstm/ff/dvrl, DVRL's for the others, the previous-action encoding for ff; for dpfrl, those its belief
components declare they leave unread, :func:`dpfrl.belief.particle_filter.unused_options`: the MGF options
without the MGF summary, alpha without resampling, ...); :func:`check_options` raises a one-line ``ConfigError`` when an
override changed one of them (it compares the config before and after the overrides, so a preset's own
values never trigger it). The CLI calls it after ``--set`` (:func:`dpfrl.experiments.runspec.resolve_config`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from dpfrl.belief.compatibility import FOBS_MODELS as FOBS_MODELS  # the models the contrastive loss applies to
from dpfrl.belief.particle_filter import BeliefConfig
from dpfrl.errors import ConfigError
from dpfrl.models.config import ModelConfig
from dpfrl.models.cores import get_core  # importing dpfrl.models registers every core kind, dvrl included
from dpfrl.training.config import TrainConfig

__all__ = ["MODELS", "ModelEntry", "apply_model", "check_options", "get_model", "inapplicable_options", "name_of"]


@dataclass(frozen=True)
class ModelEntry:
    """A named model: what it is, how it changes a preset's ``ModelConfig``, and algorithm settings."""

    description: str
    transform: Callable[[ModelConfig], ModelConfig]
    algo_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Per algorithm name, ``AlgoConfig`` fields this model sets when the run uses that algorithm."""


def _belief(**changes) -> Callable[[ModelConfig], ModelConfig]:
    def transform(model: ModelConfig) -> ModelConfig:
        return dataclasses.replace(model, kind="dpfrl", belief=dataclasses.replace(model.belief, **changes))
    return transform


def _without_belief(kind: str) -> Callable[[ModelConfig], ModelConfig]:
    def transform(model: ModelConfig) -> ModelConfig:
        return dataclasses.replace(model, kind=kind, belief=BeliefConfig())
    return transform


def _dvrl(model: ModelConfig) -> ModelConfig:
    dvrl = dataclasses.replace(model.dvrl, num_particles=model.belief.num_particles)
    return dataclasses.replace(model, kind="dvrl", dvrl=dvrl, belief=BeliefConfig())


MODELS: dict[str, ModelEntry] = {
    "dpfrl": ModelEntry("DPFRL (paper): PF-GRU particles, discriminative f_obs, soft-resampling, mean + MGF summary",
                        _belief()),
    "gru": ModelEntry("GRU policy baseline: h_t = GRUCell([enc(o_t), enc(a_t-1)], h_t-1)", _without_belief("gru")),
    "lstm": ModelEntry("LSTM policy (the recurrent peers' core): (h_t, c_t) = LSTMCell([enc(o_t), enc(a_t-1)], (h, c)_t-1)",
                       _without_belief("lstm")),
    "ff": ModelEntry("memoryless feed-forward policy on enc(o_t) (a floor for memory tasks)", _without_belief("ff")),
    "dvrl": ModelEntry("DVRL (Igl et al. 2018): variational SMC, generative emission, systematic resampling, "
                       "GRU over particles, ELBO loss x algo.encoding_loss_coef; A2C lr 2e-4",
                       _dvrl, {"a2c": {"lr": 2e-4}}),
    "dpfrl-generative": ModelEntry("ablation: f_obs replaced by a generative pixel-wise Gaussian log p(o | h), "
                                   "RL loss only", _belief(compatibility="generative")),
    "dpfrl-p1": ModelEntry("ablation: DPFRL with one particle (K = 1)", _belief(num_particles=1)),
    "dpfrl-mean": ModelEntry("ablation: the mean particle as the belief summary (no MGF features)", _belief(summary="mean")),
    "dpfrl-grumerge": ModelEntry("ablation: a GRU over the particles [h_i, w_i] as the belief summary",
                                 _belief(summary="gru")),
    "dpfrl-pflstm": ModelEntry("variant: PF-LSTM particles [h, c] (PF-RNNs' LSTM counterpart) instead of PF-GRU",
                               _belief(cell="pflstm")),
}


def name_of(model: ModelConfig) -> str:
    """The ``dpfrl models`` name of a model config: the entries whose transform leaves its kind and belief as
    they are. The plain ``dpfrl`` entry gives way to the ablations that match; several matching ablations are
    joined (``dpfrl-p1-mean``)."""
    names = [name for name, entry in MODELS.items() if _keeps(entry, model)]
    ablations = [name for name in names if name != "dpfrl" and name.startswith("dpfrl-")]
    if ablations:
        return "-".join(["dpfrl", *(name.removeprefix("dpfrl-") for name in ablations)])
    return names[0] if names else model.kind


def _keeps(entry: ModelEntry, model: ModelConfig) -> bool:
    out = entry.transform(model)
    return out.kind == model.kind and out.belief == model.belief


def get_model(name: str) -> ModelEntry:
    if name not in MODELS:
        raise ConfigError(f"unknown model {name!r}; known models: {', '.join(MODELS)}")
    return MODELS[name]


def apply_model(config: TrainConfig, name: str) -> TrainConfig:
    """``config`` with the model ``name``: its ModelConfig transform and its settings for ``config.algo.name``."""
    entry = get_model(name)
    try:
        config = dataclasses.replace(config, model=entry.transform(config.model))
        algo = entry.algo_overrides.get(config.algo.name, {})
        if algo:
            config = dataclasses.replace(config, algo=dataclasses.replace(config.algo, **algo))
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"model {name!r}: {exc}") from None
    return config


# ----- which options apply -----
def inapplicable_options(model: ModelConfig) -> dict[str, str]:
    """The ``model.*`` keys this config does not use, each with the reason (one short clause), as the model kind's
    core declares them (``Core.unused_options``; for dpfrl, from the belief's own parts)."""
    return get_core(model.kind).unused_options(model)


def check_options(before: ModelConfig, after: ModelConfig) -> None:
    """Raise ``ConfigError`` if going from ``before`` to ``after`` (the overrides) changed an option that
    ``after`` does not use."""
    for key, reason in inapplicable_options(after).items():
        old, new = _get(before, key), _get(after, key)
        if old != new:
            raise ConfigError(f"model.{key}={new!r} does not apply to model kind {after.kind!r} "
                              f"({reason}); see `dpfrl models`")


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj
