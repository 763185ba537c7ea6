"""dpfrl: Discriminative Particle Filter Reinforcement Learning (Ma et al., ICLR 2020).

``dpfrl.train(env, model="dpfrl", ...) -> Run`` and ``dpfrl.load(run_dir) -> Run`` are the Python API
(:mod:`dpfrl.experiments.api`, imported on first use so that ``import dpfrl`` stays light).
"""

__version__ = "0.1.0"  # pyproject.toml reads it; CITATION.cff repeats it (tests/test_project_files.py)

__all__ = ["Policy", "Run", "load", "train"]

_API = {"train", "load", "Run", "Policy"}


def __getattr__(name: str):
    if name in _API:
        from dpfrl.experiments import api

        return getattr(api, name)
    raise AttributeError(f"module 'dpfrl' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_API])
