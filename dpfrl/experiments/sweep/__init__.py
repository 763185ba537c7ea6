"""``dpfrl sweep``: a grid of runs (presets x models x seeds x varied overrides) as Ray Tune trials.

Each trial is one ordinary run directory, ``OUT/<preset>/<model>/s<seed>[/<vary-tag>]``, trained by the same
code as ``dpfrl train`` (:func:`dpfrl.experiments.lifecycle.run_training`), so every trial has the usual config.json, metrics.jsonl,
tb/, checkpoints/last.pt, summary.json and learning_curve.png. Running the same sweep again skips the
finished trials (summary.json says ``finished`` at ``step >= total_steps``), resumes the interrupted ones
from their checkpoints and starts the rest; a run directory whose env, model, algo or seed differ from the
trial's is refused before anything runs.

Ray (``pip install 'dpfrl[ray]'``) is optional: ``--local-sequential`` runs the trials one after another in
this process. With Ray, each trial is a Tune function trainable wrapping our trainer; it reports its final
metrics with ``ray.tune.report``. ``ray.init()`` starts a local Ray unless ``--address`` names a cluster.
"""

from dpfrl.experiments.sweep.command import add_parser, cmd_sweep
from dpfrl.experiments.sweep.executors import RAY_HINT, RayMissingError, ray_trial_result, run_ray, run_sequential
from dpfrl.experiments.sweep.grid import GRID_KEYS, Grid, Trial, expand, grid_from_args, load_grid_file
from dpfrl.experiments.sweep.trials import run_trial, trial_state

__all__ = ["GRID_KEYS", "RAY_HINT", "Grid", "RayMissingError", "Trial", "add_parser", "cmd_sweep", "expand", "grid_from_args",
           "load_grid_file", "ray_trial_result", "run_ray", "run_sequential", "run_trial", "trial_state"]
