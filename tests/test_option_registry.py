"""Which belief options a config uses: the components' declarations (dpfrl.belief.options) give, for a grid of
configs, exactly the table frozen from the if/elif rules they replaced (tests/data/inapplicable_options.json)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from dpfrl.belief.particle_filter import BeliefConfig
from dpfrl.experiments.models import inapplicable_options
from dpfrl.models.config import ModelConfig

TABLE = json.loads((Path(__file__).parent / "data" / "inapplicable_options.json").read_text())
"""The frozen outputs: ``reasons`` (indexed by the rows), ``kinds`` (the non-dpfrl models with the default belief),
``dpfrl`` (rows ``[[summary, mgf_activation, compatibility, fobs, cell, resample, contrastive_coef], items]``) and
``dpfrl_rest`` (the non-belief items every dpfrl row ends with)."""
FIELDS = ("summary", "mgf_activation", "compatibility", "fobs", "cell", "resample", "contrastive_coef")


def _expected(items: list) -> list[tuple[str, str]]:
    return [(key, TABLE["reasons"][index]) for key, index in items]


def _belief(values: list) -> BeliefConfig:
    options = dict(zip(FIELDS, values, strict=True))
    return BeliefConfig(**options, fobs_hidden=8 if options["fobs"] == "mlp" else 0)


@pytest.mark.parametrize("row", TABLE["dpfrl"], ids=lambda row: "-".join(map(str, row[0])))
def test_dpfrl_options_match_the_frozen_table(row):
    model = dataclasses.replace(ModelConfig(), kind="dpfrl", belief=_belief(row[0]))
    assert list(inapplicable_options(model).items()) == _expected(row[1]) + _expected(TABLE["dpfrl_rest"])


@pytest.mark.parametrize("kind", sorted(TABLE["kinds"]))
def test_other_kinds_match_the_frozen_table(kind):
    model = dataclasses.replace(ModelConfig(), kind=kind)
    assert list(inapplicable_options(model).items()) == _expected(TABLE["kinds"][kind])


def test_the_grid_covers_every_valid_combination():
    assert len(TABLE["dpfrl"]) == 252
