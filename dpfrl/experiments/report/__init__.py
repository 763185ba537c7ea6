"""``dpfrl report``: tables and figures over many runs (a sweep directory, or any run directories).

Runs are found recursively (any directory holding config.json and metrics.jsonl), grouped by task (the
preset, or the env name for runs without one, trained with ``generic`` or on another env than the preset's
own; runs of one task must have identical env configs) and by
model (the model's name, as ``dpfrl models`` lists them, recovered from its config; runs whose model or
algo configs differ otherwise are separate rows, labelled by what differs). Seeds of one group are averaged.

Written to ``--out``:

* ``results.md`` and ``results.csv``: mean ± standard error over seeds of the final score (the paper's
  definition: the mean over the parallel envs of each env's last completed episode, i.e. ``score`` of a
  run's last metrics line), the mean of the last 10% of the logged ``episode_return`` values, the
  validation score where runs have one, POPGym's MMER for POPGym runs, and, from summary.json, the final
  evaluation return and the training wall-clock; the paper's number beside ours
  where the task is one of the paper's (:mod:`dpfrl.experiments.paper_results`). ``runs.csv`` holds the same figures per run.
* ``curves/<task>.png`` and ``.svg``: mean episode return over seeds on a common grid of agent steps (each
  run linearly interpolated), with a shaded ± standard-error band.
* ``mountain_hike_final_vs_l.png`` and ``.svg``: final score against the noise length l, one line per model
  (the paper's Fig. 4, left panel), where Mountain Hike runs are present.
* ``curves/<task>_belief.png`` and ``.svg``: the logged belief metrics of :data:`BELIEF_METRICS` (the particle
  models' ESS after and before resampling, particle spread, transition std and log-weight spread), one panel
  per metric, mean over seeds ± standard error, where runs of the task logged any of them.
"""

from dpfrl.experiments.report.command import add_parser, cmd_report, collect, write_report
from dpfrl.experiments.report.figures import BELIEF_METRICS, mean_curve, plot_belief_curves, plot_curves, plot_mountain_hike
from dpfrl.experiments.report.groups import Group, build_groups
from dpfrl.experiments.report.runs import RUN_FIGURES, ReportError, Run, find_runs, load_run, model_name, run_figure
from dpfrl.experiments.report.tables import (
    GROUP_COLUMNS,
    MMER_CAPTION,
    PAPER_CAPTION,
    RUN_COLUMNS,
    RUN_FIGURE_COLUMNS,
    SCORE_CAPTION,
    markdown,
    write_csvs,
)

__all__ = ["BELIEF_METRICS", "GROUP_COLUMNS", "MMER_CAPTION", "PAPER_CAPTION", "RUN_COLUMNS", "RUN_FIGURES",
           "RUN_FIGURE_COLUMNS", "SCORE_CAPTION", "Group", "ReportError", "Run", "add_parser", "build_groups",
           "cmd_report", "collect", "find_runs", "load_run", "markdown", "mean_curve", "model_name",
           "plot_belief_curves", "plot_curves", "plot_mountain_hike", "run_figure", "write_csvs", "write_report"]
