"""The peer methods, which steer by the episodes' robustness: cross-entropy importance sampling and splitting.

Modules: space (P_X as a latent or finite space to move in), cross_entropy (CrossEntropyEstimator, O'Kelly et al.
2018, and its hybrid with the AVF), splitting (SplittingEstimator, adaptive multilevel splitting on initial
conditions, Norden et al. 2019).
"""

from advgym.estimation.peers.cross_entropy import CrossEntropyEstimator
from advgym.estimation.peers.space import FiniteSpace, GaussianMixture, LatentSpace, seam_space
from advgym.estimation.peers.splitting import SplittingEstimator

__all__ = ["CrossEntropyEstimator", "FiniteSpace", "GaussianMixture", "LatentSpace", "SplittingEstimator", "seam_space"]
