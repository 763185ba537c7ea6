"""``dpfrl visualize``: the particle belief of a trained DPFRL-family model over one evaluation episode.

One episode of env 0 with a fresh belief (evaluation seed, deterministic actions unless ``--sampled``); at
every step the particles ``h^i`` and weights ``w^i`` after the belief update are recorded. Written to ``--out``
(existing files are never overwritten):

* ``belief_pca.png``: the particles of the chosen steps projected on the first two principal components of
  all the episode's particles (one basis for every panel, numpy SVD), coloured and sized by weight, one
  panel per step (as the paper's appendix figure);
* ``ess.png``: the effective sample size 1 / sum_i w_i^2 over the episode;
* ``belief.mp4`` (or ``.gif``): the episode's frames (as evaluation's videos, :mod:`dpfrl.envs.video`) with the
  particle cloud beside them;
* ``belief_states.png`` (envs that report ``true_state``, e.g. two-doors): the true state over the episode, on
  the env's exact belief where it has one (``exact_belief``), above the particle weights of every step;
* ``belief.npz``: the recorded particles, log-weights, ESS and the 2-D projection (and the true state and
  exact belief, where the env has them).

Models without particles (gru, ff) are refused with one line.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dpfrl.errors import ConfigError

__all__ = ["BeliefEpisode", "add_parser", "cmd_visualize", "find_belief", "pca_2d", "record_episode"]

OUTPUTS = ("belief_pca.png", "ess.png", "belief.npz")


def find_belief(state: Any):
    """The ``ParticleBelief`` inside a core state (itself, or a field of a tuple state), else None."""
    from dpfrl.belief.particles import ParticleBelief

    if isinstance(state, ParticleBelief):
        return state
    if isinstance(state, tuple):
        for part in state:
            found = find_belief(part)
            if found is not None:
                return found
    return None


@dataclass
class BeliefEpisode:
    particles: np.ndarray  # [T, K, H]
    log_weights: np.ndarray  # [T, K]
    ess: np.ndarray  # [T]
    frames: list[np.ndarray] | None  # T frames (frame t: what the policy saw at step t), None without frames
    episode_return: float | None  # None when the episode did not end within max_steps
    true_state: np.ndarray | None = None  # [T] the env's true discrete state at step t (envs with ``true_state``)
    exact_belief: np.ndarray | None = None  # [T, S] the env's exact belief at step t (envs with ``exact_belief``)

    @property
    def weights(self) -> np.ndarray:
        return np.exp(self.log_weights)


def record_episode(model, config, seed: int, max_steps: int, deterministic: bool = True,
                   device: str = "cpu") -> BeliefEpisode:
    """Run env 0 of a fresh 1-env evaluation env until its first scoring episode ends (or ``max_steps``)."""
    from dpfrl.training.evaluation import EvaluationLoop
    from dpfrl.training.trainer import resolve_device

    dev = resolve_device(device)
    model.to(dev)
    particles, log_weights, ess, true_state, exact = [], [], [], [], []
    episode_return = None
    with EvaluationLoop(model, config, 1, seed, dev, deterministic, frames=True) as run:
        raw = run.env.unwrapped
        for _ in range(max_steps):
            if hasattr(raw, "true_state"):  # the state behind the observation this step reads
                true_state.append(int(np.asarray(raw.true_state)[0]))
            if hasattr(raw, "exact_belief"):
                exact.append(np.asarray(raw.exact_belief)[0])
            step, ended = run.step()
            belief = find_belief(step.out.state.core)
            particles.append(belief.particles[0].double().cpu().numpy())
            log_weights.append(belief.log_weights[0].double().cpu().numpy())
            ess.append(float(belief.effective_sample_size()[0]))
            episode_return = ended.return_of(0)
            if episode_return is not None:
                break
    # without frames (an env that has none) the video shows the particle cloud alone
    frames = run.recorder.frames[:len(particles)] if run.recorder is not None else None
    return BeliefEpisode(np.stack(particles), np.stack(log_weights), np.asarray(ess), frames, episode_return,
                         np.asarray(true_state) if true_state else None, np.stack(exact) if exact else None)


def plot_state_timeline(ep: BeliefEpisode, path: Path, title: str) -> None:
    """For an env with a true state: the exact belief over states (grey scale, where the env has one) with the true
    state (red) over the episode, above the particle weights at every step (sorted, one column per step)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(ep.ess))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 5.2), sharex=True)
    try:
        if ep.exact_belief is not None:
            top.imshow(ep.exact_belief.T, aspect="auto", origin="lower", cmap="Greys", vmin=0, vmax=1,
                       extent=(-0.5, len(t) - 0.5, -0.5, ep.exact_belief.shape[1] - 0.5))
        top.plot(t, ep.true_state, "o-", color="tab:red", markersize=3, linewidth=1.0, label="true state")
        top.set_ylabel("state (exact belief in grey)" if ep.exact_belief is not None else "state")
        top.legend(fontsize=8, loc="upper right")
        top.set_title(title, fontsize=9)
        weights = -np.sort(-ep.weights, axis=1)
        image = bottom.imshow(weights.T, aspect="auto", origin="lower", cmap="viridis", vmin=0,
                              extent=(-0.5, len(t) - 0.5, -0.5, weights.shape[1] - 0.5))
        bottom.set_ylabel("particle (sorted by weight)")
        bottom.set_xlabel("episode step")
        fig.colorbar(image, ax=bottom, label="weight")
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)


def pca_2d(particles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[T, K, H]`` -> the projection ``[T, K, 2]`` on the first two principal components of all T*K
    particles, and the fraction of variance each explains (zeros when the particles do not vary)."""
    t, k, h = particles.shape
    flat = particles.reshape(t * k, h).astype(np.float64)
    centred = flat - flat.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    comps = vt[:2]
    proj = centred @ comps.T
    if proj.shape[1] < 2:
        proj = np.pad(proj, ((0, 0), (0, 2 - proj.shape[1])))
    var = s**2
    explained = var[:2] / var.sum() if var.sum() > 0 else np.zeros(min(2, var.size))
    return proj.reshape(t, k, 2), np.pad(explained, (0, 2 - explained.size))


def _limits(proj: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    lims = []
    for d in range(2):
        lo, hi = float(proj[..., d].min()), float(proj[..., d].max())
        pad = 0.08 * (hi - lo) if hi > lo else 1.0
        lims.append((lo - pad, hi + pad))
    return lims[0], lims[1]


def plot_pca_panels(ep: BeliefEpisode, proj: np.ndarray, explained: np.ndarray, steps: list[int], path: Path,
                    title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(len(steps), 6)
    rows = math.ceil(len(steps) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols + 0.8, 2.6 * rows + 0.6), squeeze=False)
    xlim, ylim = _limits(proj)
    w = ep.weights
    vmax = float(w.max()) if w.size else 1.0
    try:
        for ax in axes.flat[len(steps):]:
            ax.set_visible(False)
        scatter = None
        for ax, t in zip(axes.flat, steps, strict=False):
            scatter = ax.scatter(proj[t, :, 0], proj[t, :, 1], c=w[t], cmap="viridis", vmin=0.0, vmax=vmax,
                                 s=15 + 250 * w[t], edgecolors="k", linewidths=0.3)
            ax.set_xlim(xlim)
            ax.set_ylim(ylim)
            ax.set_title(f"t = {t}, ESS {ep.ess[t]:.1f}", fontsize=9)
            ax.tick_params(labelsize=7)
        fig.suptitle(f"{title}\nparticles on PC1/PC2 of the episode (explained variance "
                     f"{explained[0]:.0%} / {explained[1]:.0%})", fontsize=10)
        fig.tight_layout()
        if scatter is not None:
            fig.colorbar(scatter, ax=axes.ravel().tolist(), label="particle weight", shrink=0.8)
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)


def plot_ess(ep: BeliefEpisode, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = ep.particles.shape[1]
    fig, ax = plt.subplots(figsize=(6.0, 3.4))
    try:
        ax.plot(np.arange(len(ep.ess)), ep.ess, linewidth=1.5, label="effective sample size")
        ax.axhline(k, color="0.5", linestyle="--", linewidth=1.0, label=f"K = {k}")
        ax.set_ylim(0, k * 1.08)
        ax.set_xlabel("episode step")
        ax.set_ylabel("ESS = 1 / sum w_i^2")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)


def video_frames(ep: BeliefEpisode, proj: np.ndarray) -> list[np.ndarray]:
    """Each step's frame with the 2-D particle cloud (same axes throughout) to its right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    height = max(ep.frames[0].shape[0], 240) if ep.frames else 320
    fig, ax = plt.subplots(figsize=(height / 100, height / 100), dpi=100)
    xlim, ylim = _limits(proj)
    w = ep.weights
    out = []
    try:
        ax.set_xlim(xlim)
        ax.set_ylim(ylim)
        ax.set_xlabel("PC1", fontsize=7)
        ax.set_ylabel("PC2", fontsize=7)
        ax.tick_params(labelsize=6)
        scatter = ax.scatter(proj[0, :, 0], proj[0, :, 1], c=w[0], cmap="viridis", vmin=0.0, vmax=float(w.max()),
                             s=10 + 150 * w[0], edgecolors="k", linewidths=0.3)
        title = ax.set_title(f"belief t = {len(ep.ess)}, ESS {ep.particles.shape[1]:.1f}", fontsize=8)  # sized for layout
        fig.tight_layout()
        for t in range(len(ep.ess)):
            scatter.set_offsets(proj[t])
            scatter.set_array(w[t])
            scatter.set_sizes(10 + 150 * w[t])
            title.set_text(f"belief t = {t}, ESS {ep.ess[t]:.1f}")
            fig.canvas.draw()
            cloud = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]  # the Agg canvas
            if ep.frames:
                frame = ep.frames[t]
                h = max(frame.shape[0], cloud.shape[0])
                parts = [np.pad(img, ((0, h - img.shape[0]), (0, 0), (0, 0)), constant_values=255)
                         for img in (frame, cloud)]
                cloud = np.concatenate(parts, axis=1)
            out.append(cloud.astype(np.uint8))
    finally:
        plt.close(fig)
    return out


def _parse_steps(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        steps = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--steps: expected comma-separated step numbers, e.g. 0,10,20, got {text!r}") from None
    if not steps or min(steps) < 0:
        raise ConfigError(f"--steps: expected step numbers >= 0, got {text!r}")
    return list(dict.fromkeys(steps))


def add_parser(subparsers):
    v = subparsers.add_parser(
        "visualize", help="the particle belief over one episode (PCA panels, ESS, video)",
        description="Run one evaluation episode of a DPFRL-family run with a fresh belief and draw its particles: "
                    "a PCA of the particles at chosen steps coloured by weight, the effective sample size over "
                    "time, and a video of the episode with the particle cloud beside the frame.")
    v.add_argument("run_dir", type=Path, help="run directory or checkpoint file")
    v.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (files are never overwritten)")
    v.add_argument("--episode-seed", type=int, default=12345, help="evaluation env seed (default 12345)")
    v.add_argument("--steps", help="comma-separated steps for the PCA panels (default: 6 evenly spaced)")
    v.add_argument("--max-steps", type=int, default=1000, help="stop an episode that runs longer (default 1000)")
    v.add_argument("--video-format", choices=("mp4", "gif"), default="mp4")
    v.add_argument("--sampled", action="store_true", help="sample actions (default: deterministic)")
    v.add_argument("--device", default="cpu")
    v.set_defaults(func=cmd_visualize)
    return v


def cmd_visualize(args) -> int:
    from dpfrl.envs.video import write_video
    from dpfrl.experiments.report import model_name
    from dpfrl.training.evaluation import load_policy

    steps = _parse_steps(args.steps)
    if args.max_steps < 1:
        raise ConfigError(f"--max-steps: expected >= 1, got {args.max_steps}")
    out = Path(args.out)
    paths = [out / name for name in OUTPUTS] + [out / "belief_states.png", out / f"belief.{args.video_format}"]
    for path in paths:
        if path.exists():
            raise FileExistsError(f"{path} exists; refusing to overwrite it (remove it or choose another --out)")
    model, config, _ = load_policy(args.run_dir, device=args.device)
    name = model_name(dataclasses.asdict(config.model))
    if find_belief(model.initial_state(1).core) is None:
        raise ConfigError(f"{args.run_dir}: model {name!r} has no particles to visualize; visualize needs a "
                          f"particle-belief model (dpfrl, its ablations, dvrl)")
    ep = record_episode(model, config, args.episode_seed, args.max_steps, not args.sampled, args.device)
    t_max = len(ep.ess) - 1
    if steps is None:
        steps = sorted({round(float(x)) for x in np.linspace(0, t_max, min(6, t_max + 1))})
    bad = [s for s in steps if s > t_max]
    if bad:
        raise ConfigError(f"--steps: step {bad[0]} is past the episode's last step {t_max}")
    proj, explained = pca_2d(ep.particles)
    ended = (f"return {ep.episode_return:.1f}" if ep.episode_return is not None
             else f"first {len(ep.ess)} steps, episode not finished")
    title = f"{args.run_dir} ({name}), episode seed {args.episode_seed}, {ended}"
    out.mkdir(parents=True, exist_ok=True)
    plot_pca_panels(ep, proj, explained, steps, out / "belief_pca.png", title)
    plot_ess(ep, out / "ess.png", title)
    extra: dict[str, Any] = {}  # Any: np.savez's **kwds would otherwise also match its allow_pickle: bool
    if ep.true_state is not None:
        plot_state_timeline(ep, out / "belief_states.png", title)
        extra["true_state"] = ep.true_state
        if ep.exact_belief is not None:
            extra["exact_belief"] = ep.exact_belief
    np.savez(out / "belief.npz", particles=ep.particles, log_weights=ep.log_weights, ess=ep.ess, pca=proj,
             explained_variance=explained, steps=np.asarray(steps), **extra)
    write_video(out / f"belief.{args.video_format}", video_frames(ep, proj))
    print(f"visualize: {len(ep.ess)} steps ({ended}); wrote {', '.join(str(p) for p in paths if p.exists())}")
    return 0
