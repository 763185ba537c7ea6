"""dpfrl: Discriminative Particle Filter Reinforcement Learning (Ma et al., ICLR 2020)."""

__version__ = "0.1.0"
