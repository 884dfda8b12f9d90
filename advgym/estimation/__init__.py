"""Risk estimation: the failure probability p with an honest interval, and the statistics behind it.

Modules: bounds (finite-sample upper confidence bounds), estimates (the Estimate record), anytime (confidence
sequences valid at every episode), hedged (certifying p < p0 on VMC and AVF episodes together), estimators
(VMCEstimator, AVFEstimator), cells and stratified
(AdaptiveAVFEstimator), selection (the most reliable of several checkpoints).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data, advgym.avf.
"""
