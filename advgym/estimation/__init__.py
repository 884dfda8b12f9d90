"""Risk estimation: the failure probability p with an honest interval, and the statistics behind it.

Every estimator subclasses :class:`Estimator` (base: the extension point, the :class:`Estimate` and the
:class:`EstimationRecord` it returns, the :class:`Seam` it runs on). Modules and packages: vmc
(VMCEstimator), proposal (the AVF estimator's proposal q, its plan, the rejection sampler), importance
(AVFEstimator), stratified (AdaptiveAVFEstimator: by P_X's components, in adaptive stages), peers
(CrossEntropyEstimator and SplittingEstimator, which steer by robustness, and the spaces they move in),
anytime (confidence sequences valid at every episode, runs that stop at a target, hedged certification),
intervals (exact, gamma and finite-sample bounds), selection (the most reliable of several checkpoints).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf.
"""

from advgym.estimation.base import (
    AnytimeResult,
    Estimate,
    EstimationError,
    EstimationRecord,
    Estimator,
    Plan,
    RolloutOptions,
    Seam,
    SplittingDetails,
    UnsupportedTarget,
    WeightDetails,
)
from advgym.estimation.importance import AVFEstimator
from advgym.estimation.intervals import (
    betting_upper_bound,
    certified_upper_bound,
    clopper_pearson,
    empirical_bernstein_upper_bound,
    gamma_interval,
    vmc_estimate,
)
from advgym.estimation.peers import CrossEntropyEstimator, FiniteSpace, LatentSpace, SplittingEstimator
from advgym.estimation.proposal import (
    Proposal,
    ProposalPlan,
    check_alpha,
    importance_sampling_estimate,
    rejection_sample,
)
from advgym.estimation.selection import SelectionResult, select_most_reliable
from advgym.estimation.stratified import AdaptiveAVFEstimator, StagedPlan
from advgym.estimation.vmc import VMCEstimator

__all__ = [
    "AVFEstimator",
    "AdaptiveAVFEstimator",
    "AnytimeResult",
    "CrossEntropyEstimator",
    "Estimate",
    "EstimationError",
    "EstimationRecord",
    "Estimator",
    "FiniteSpace",
    "LatentSpace",
    "Plan",
    "Proposal",
    "ProposalPlan",
    "RolloutOptions",
    "Seam",
    "SelectionResult",
    "SplittingDetails",
    "SplittingEstimator",
    "StagedPlan",
    "UnsupportedTarget",
    "VMCEstimator",
    "WeightDetails",
    "betting_upper_bound",
    "certified_upper_bound",
    "check_alpha",
    "clopper_pearson",
    "empirical_bernstein_upper_bound",
    "gamma_interval",
    "importance_sampling_estimate",
    "rejection_sample",
    "select_most_reliable",
    "vmc_estimate",
]
