"""The particle-filter machinery can filter: with a fixed random-walk transition and an f_obs equal to the true
log-likelihood, the weighted particles of ``ParticleFilter.step`` (transition, weight update, soft-resampling)
match the exact posterior of a linear-Gaussian model (the Kalman filter) within Monte-Carlo tolerance."""

import math

import pytest
import torch
from torch import nn

from dpfrl.belief.compatibility import CompatibilityFunction
from dpfrl.belief.particle_filter import BeliefConfig, ParticleFilter

Q, R = 0.5, 0.4  # transition and observation noise std


class RandomWalk(nn.Module):
    """h' = h + Q eps, with the step's stored noise eps (not learned)."""

    hidden_size = state_size = 1

    def forward(self, particles, x, noise=None, return_std=False):
        out = particles + Q * noise
        return (out, torch.full_like(out, Q)) if return_std else out

    def hidden(self, particles):
        return particles


class TrueLikelihood(CompatibilityFunction):
    """log f_obs(h, o) = log N(o; h, R^2), the model's own likelihood."""

    def __init__(self):
        super().__init__(1, 1)

    def project(self, x):
        return None  # reads x itself, not a learned projection of it

    def log_compatibility(self, hidden, x, projected=None):
        return -0.5 * ((x[:, None, 0] - hidden[..., 0]) / R) ** 2 - math.log(R * math.sqrt(2 * math.pi))


def kalman(observations):
    """Posterior means and variances [T, B] of h_t given o_1..t, with h_0 = 0 exactly."""
    mean, var = torch.zeros_like(observations[0]), torch.zeros_like(observations[0])
    means, variances = [], []
    for o in observations:
        var = var + Q**2
        gain = var / (var + R**2)
        mean, var = mean + gain * (o - mean), (1 - gain) * var
        means.append(mean)
        variances.append(var)
    return torch.stack(means), torch.stack(variances)


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_weights_converge_to_the_exact_posterior(alpha):
    torch.manual_seed(0)
    k, b, t_len = 4000, 4, 12
    config = BeliefConfig(hidden_size=1, num_particles=k, alpha=alpha, num_mgf_features=2, check_finite=False)
    pf = ParticleFilter(config, 1, 1)
    pf.transition, pf.compatibility = RandomWalk(), TrueLikelihood()
    pf.double()
    g = torch.Generator().manual_seed(1)
    truth = torch.cumsum(Q * torch.randn(t_len, b, generator=g, dtype=torch.float64), 0)
    obs = truth + R * torch.randn(t_len, b, generator=g, dtype=torch.float64)
    want_mean, want_var = kalman(obs)
    belief, act = pf.initial_belief(b), torch.zeros(b, 1, dtype=torch.float64)
    ess, far_from_prior = [], 0
    for t in range(t_len):
        belief, _, diagnostics, _ = pf.step_with_aux(belief, obs[t][:, None], act, generator=g)
        w, h = belief.weights, belief.particles[..., 0]
        mean = (w * h).sum(-1)
        var = (w * (h - mean[:, None]) ** 2).sum(-1)
        tolerance = 0.25 * want_var[t].sqrt()  # resampling's Monte-Carlo error at K = 4000 is ~0.1-0.2 std
        assert ((mean - want_mean[t]).abs() < tolerance).all(), (t, mean, want_mean[t])
        torch.testing.assert_close(var, want_var[t], rtol=0.15, atol=0)
        far_from_prior += int(((want_mean[t] - 0.0).abs() > tolerance).sum())  # the prior's mean is 0
        ess.append(diagnostics["ess_before_resampling"])
    assert float(torch.stack(ess).mean()) < 0.8 * k  # the observation really reweights the particles
    assert far_from_prior > b * t_len // 2  # and a filter that ignored it would fail the tolerance
