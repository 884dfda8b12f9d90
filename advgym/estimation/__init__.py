"""Risk estimation: the failure probability p with an honest interval, and the statistics behind it.

Modules: bounds (finite-sample upper confidence bounds), estimates (the Estimate record), anytime (confidence
sequences valid at every episode), hedged (certifying p < p0 on VMC and AVF episodes together), proposal (the AVF
estimator's proposal q, its plan, the rejection sampler), estimators (VMCEstimator, AVFEstimator), stopping
(anytime-valid runs that stop once p is known well enough), cells and stratified (AdaptiveAVFEstimator), selection
(the most reliable of several checkpoints); the peer methods, which steer by robustness: peer_space (P_X as a
latent or finite space), cross_entropy (CrossEntropyEstimator) and splitting (SplittingEstimator).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf.
"""
