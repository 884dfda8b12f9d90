"""The training data: what the agent under training did, and the run directory that records it.

Modules: theta (θ = training progress and exploration noise), dataset (FailureDataset of (x, θ, C)), callbacks
(AVFDataCallback, the SB3 callback that records it), checkpoints (the checkpoint index), continuation (data from
the policy itself under exploration noise, when there is no training data), zoo (rl-zoo3 run folders), rundir
(reading a training run directory).

May import: advgym.wrappers, advgym.common, advgym.engine.
"""
