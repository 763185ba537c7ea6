"""The belief registries (summaries, cells, compatibilities) and the options their entries declare: for a grid of
configs the declarations give exactly the table frozen from the if/elif rules they replaced
(tests/data/inapplicable_options.json)."""

from __future__ import annotations

import copy as copy_module
import dataclasses
import json
import pickle
from pathlib import Path

import pytest

from dpfrl.belief.compatibility import COMPATIBILITIES, make_compatibility, register_compatibility
from dpfrl.belief.particle_filter import BeliefConfig
from dpfrl.belief.summary import SUMMARIES, BeliefSummary, MGFSummary, register_summary
from dpfrl.belief.transition import CELLS, make_transition, register_cell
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


@pytest.mark.parametrize(("build", "message"), [
    (lambda: make_transition("gru", 3, 4, 0.0), "cell: expected one of pfgru, pflstm, pfgru-authors, got 'gru'"),
    (lambda: make_compatibility("exact", 4, 3), "compatibility: expected one of discriminative, generative, got 'exact'"),
    (lambda: BeliefSummary("max", 4), "summary: expected one of mgf, mean, gru, got 'max'"),
])
def test_an_unknown_name_is_one_line_naming_the_registered_ones(build, message):
    with pytest.raises(ValueError) as info:
        build()
    assert str(info.value) == message


@pytest.mark.parametrize(("registry", "register"), [(CELLS, register_cell), (SUMMARIES, register_summary),
                                                    (COMPATIBILITIES, register_compatibility)])
def test_a_name_cannot_be_registered_twice(registry, register):
    name, cls = next(iter(registry.items()))
    assert register(name)(cls) is cls  # the same class again is a no-op
    with pytest.raises(ValueError, match="already registered"):
        register(name)(type("Other", (cls,), {}))


def test_every_registered_class_builds_what_it_is_named():
    assert [type(BeliefSummary(kind, 4)).kind for kind in SUMMARIES] == list(SUMMARIES)
    assert [type(make_transition(cell, 3, 4, 0.0, num_particles=2)) for cell in CELLS] == list(CELLS.values())
    assert isinstance(make_compatibility("discriminative", 4, 3), COMPATIBILITIES["discriminative"])
    assert type(make_compatibility("generative", 4, 3, obs_shape=(3,))) is COMPATIBILITIES["generative"]


def test_a_summary_survives_deepcopy_and_pickling():
    summary = BeliefSummary("mgf", 4, num_features=3)
    for copy in (copy_module.deepcopy(summary), pickle.loads(pickle.dumps(summary))):
        assert type(copy) is MGFSummary and copy.output_size == 7
