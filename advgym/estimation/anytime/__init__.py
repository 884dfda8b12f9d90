"""Anytime-valid estimation: confidence sequences for p, runs that stop once p is known well enough, hedged runs.

Modules: sequence (the betting confidence sequence, its look times, the scale from its mean to p), stopping (the
target, the run to it, what it concluded), hedged (certifying p < p0 on VMC and AVF episodes together), blocks
(sequences drawn in blocks as they are read, up to any cap).
"""

from advgym.estimation.anytime.blocks import BlockColumn, BlockRows, EpisodeSeeds
from advgym.estimation.anytime.hedged import HedgedSequence, decide_runs, hedged_scale, next_source, run_hedged
from advgym.estimation.anytime.sequence import (
    BettingConfidenceSequence,
    Scale,
    avf_scale,
    bounds_path,
    check_schedule,
    vmc_scale,
    y_of,
)
from advgym.estimation.anytime.stopping import anytime_result, run_sequence, stopping_rule, vmc_items

__all__ = [
    "BettingConfidenceSequence",
    "BlockColumn",
    "BlockRows",
    "EpisodeSeeds",
    "HedgedSequence",
    "Scale",
    "anytime_result",
    "avf_scale",
    "bounds_path",
    "check_schedule",
    "decide_runs",
    "hedged_scale",
    "next_source",
    "run_hedged",
    "run_sequence",
    "stopping_rule",
    "vmc_items",
    "vmc_scale",
    "y_of",
]
