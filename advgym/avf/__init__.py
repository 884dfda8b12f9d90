"""The AVF: the failure predictor f(x, θ) ≈ P(C = 1 | x, θ), its networks, its training and its checks.

Modules: trainer (AVFTrainer and the fit metrics), model (AVF: the fitted predictor and its file format), networks
(the torch modules), cache (fitted AVFs reused by content hash), quality (whether the AVF predicts failures better
than knowing nothing about x).

May import: advgym.wrappers, advgym.common, advgym.engine, advgym.data.
"""
