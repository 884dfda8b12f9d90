"""Continuation data when there is no training data: the policy itself under exploration noise.

The AVF is learnt from agents that fail more often than the one under test, in related ways
(Uesato et al. 2019, Section 3.3). With a training run recorded by
:class:`~advgym.AVFDataCallback` those agents are the run's own earlier, noisier selves. A policy
trained elsewhere (rl-zoo3, a colleague's run, a paper's checkpoint) comes without them, so
:func:`continuation_dataset` makes the family from the policy alone: it runs it under
:class:`~advgym.wrappers.ExplorationNoise` at several levels, on x drawn from P_X, and records
each episode as training data would be recorded, θ = (progress 1, noise level). The AVF fitted on
it is queried at the agent under test, θ = (1, 0), exactly as for a training run's data, so every
AVF file, check and default stays as it is; the noise column is what varies. Level 0 is part of the
family, so the fit sees the agent under test itself and need not extrapolate to it.

Noise may make an agent fail in another way than it fails on its own: the committed InvertedDoublePendulum
PPO fails, rarely, within its first 117 steps from a tilted start, and under any noise that makes it fail
more often it drifts off after hundreds of steps, from any start (an AVF fitted on its continuation data
ranks its own 10,000 Monte Carlo episodes no better than chance, AUC 0.47 ± 0.06; ``benchmarks/idp_avf.py``).
Where the domain declares **harder starts** (its wrapper's ``harder_starts()``: P_X made wider, and nothing
else) and they are asked for (``harder_starts=True``; ``advgym-evaluate --harder-starts``), each is one more
member of the family: the policy under test, without noise, from that harder P_X, θ = (1, 0). Its failures are
the agent's own, so the AVF learns f(x) itself, only from a wider spread of x (AUC 0.97 ± 0.03 on the same
10,000 episodes, from 1,000 continuation episodes, 285 of them from harder starts).

Every episode is appended to an :class:`~advgym.engine.episode_log.EpisodeLog` as it finishes (one
context per noise level), so an interrupted run resumes where it stopped; the finished data is a
normal :class:`~advgym.FailureDataset` (``meta.json`` + one shard), reused as is on a rerun with the
same settings. Episode j is fixed by (seed, j) alone: its member is ``j % M`` (the L noise levels, then
the harder starts), its x the j-th draw of that member's stream (P_X's, or its harder start's) drawn in
blocks, its seed ``episode_seeds(seed, ., start=2**40)[j]``
(far from the seeds evaluations use, so the AVF's data shares no randomness with the episodes it
then steers). A larger budget therefore extends a smaller one: the first N episodes of any budget
are the same.

Example:
    >>> import advgym
    >>> from advgym.data.continuation import continuation_dataset
    >>> from advgym.wrappers.synthetic import ConstantActionPolicy
    >>> data = continuation_dataset(ConstantActionPolicy(0), "advgym/Synthetic-v0", "/tmp/advgym-doctest-cont",
    ...                             episodes=60, workers=1, progress=False, policy_key="constant-0")
    >>> len(data), data.theta_names, sorted(set(data.theta[:, 1].tolist()))
    (60, ('progress', 'noise'), [0.0, 0.1, 0.2, 0.3, 0.5])

"""

from __future__ import annotations

import dataclasses
import functools
import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from advgym.common.defaults import DEFAULT_CONTINUATION_EPISODES, NOISE_LEVELS
from advgym.common.hashing import file_sha256
from advgym.common.versions import build, versions
from advgym.data.dataset import FailureDataset, read_meta
from advgym.data.theta import THETA_NAMES, theta_vector
from advgym.engine.envs import EnvLike, EnvSpec, env_spec, get_initial_condition_wrapper
from advgym.engine.episode import episode_seeds
from advgym.engine.episode_log import CachedEngine, EpisodeLog, context_key
from advgym.engine.rollout import RolloutEngine
from advgym.engine.sampling import check_planned_episodes, check_run_args
from advgym.wrappers.noise import ExplorationNoise

__all__ = [
    "CONTINUATION_DIR",
    "DEFAULT_CONTINUATION_EPISODES",
    "NOISE_LEVELS",
    "EarlyStop",
    "continuation_dataset",
    "continuation_plan",
    "noisy_env",
    "unusable_reason",
]

CONTINUATION_DIR = "continuation"
"""The dataset's directory inside an evaluation's output directory."""
X_STREAM = 31
"""x of block b: ``sample_initial_conditions(BLOCK, np.random.default_rng([seed, X_STREAM, b]))``."""
HARDER_STREAM = 32
"""x of harder start h, block b: its sampler's ``(BLOCK, np.random.default_rng([seed, HARDER_STREAM, h, b]))``."""
BLOCK = 256
SEED_START = 1 << 40
"""Continuation episode j has seed ``episode_seeds(seed, ., start=SEED_START)[j]``."""


def noisy_env(spec: EnvSpec, level: float) -> gym.Env:
    """``ExplorationNoise(spec.make(), level)``: a module-level factory, so worker processes can build it."""
    return ExplorationNoise(spec.make(), level)


def continuation_plan(
    sample: Any, episodes: int, noise_levels: Sequence[float], seed: int, harder: Sequence[Any] = ()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, episode seeds, member index) of continuation episodes ``0 .. episodes - 1``; a prefix of any longer plan.

    ``sample`` is P_X (``sample_initial_conditions(n, rng)``), ``harder`` the samplers of the domain's harder
    starts. The members are the noise levels on P_X, then each harder start without noise: episode j runs
    member ``j % (len(noise_levels) + len(harder))``, from the j-th draw of that member's own stream.
    """
    blocks = -(-episodes // BLOCK)
    xs = np.concatenate([sample(BLOCK, np.random.default_rng([seed, X_STREAM, b])) for b in range(blocks)])[:episodes]
    member = np.arange(episodes) % (len(noise_levels) + len(harder))
    for h, draw in enumerate(harder):
        rows = member == len(noise_levels) + h
        hard = np.concatenate([draw(BLOCK, np.random.default_rng([seed, HARDER_STREAM, h, b])) for b in range(blocks)])
        xs[rows] = hard[:episodes][rows]
    return xs, episode_seeds(seed, episodes, start=SEED_START), member


def _check(episodes: int, noise_levels: Sequence[float], seed: int) -> tuple[float, ...]:
    check_run_args(episodes, seed, "continuation episodes")
    check_planned_episodes(int(episodes), "continuation episodes", targets=False)  # all planned before the first
    levels = tuple(float(v) for v in noise_levels)
    if not levels or any(not 0.0 <= v <= 1.0 for v in levels) or len(set(levels)) != len(levels):
        raise ValueError(f"noise_levels must be distinct numbers in [0, 1], got {tuple(noise_levels)!r}")
    if max(levels) == 0.0:
        raise ValueError("noise_levels must include a level above 0: noise is what makes the agent fail more often")
    return levels


def _policy_identity(policy: Any, policy_key: str | None) -> tuple[str, bool]:
    """(what the episodes depend on about the policy, whether a rerun can recognise it)."""
    if policy_key is not None:
        return str(policy_key), True
    if isinstance(policy, (str, os.PathLike)) and Path(policy).is_file():
        return file_sha256(policy), True
    return f"unnamed-{uuid.uuid4().hex}", False  # an in-memory policy: nothing to recognise it by next time


def continuation_dataset(
    policy: Any,
    env: EnvLike | EnvSpec,
    out_dir: str | os.PathLike[str],
    *,
    episodes: int = DEFAULT_CONTINUATION_EPISODES,
    noise_levels: Sequence[float] = NOISE_LEVELS,
    seed: int = 0,
    deterministic: bool = True,
    workers: int | None = None,
    backend: str = "local",
    progress: bool = True,
    policy_key: str | None = None,
    log_path: str | os.PathLike[str] | None = None,
    stop_early: bool = False,
    evaluation_episodes: int | None = None,
    harder_starts: bool = False,
) -> FailureDataset:
    """Run ``policy`` under exploration noise on P_X draws and return (and save) the episodes as a FailureDataset.

    Args:
        policy: An SB3 model, a path to an SB3 ``.zip``, a callable ``obs -> action`` or a
            :class:`~advgym.engine.policies.Policy`.
        env: An env id, factory or instance with an InitialConditionWrapper, or an
            :class:`~advgym.engine.envs.EnvSpec` (an id with ``gym.make`` keyword arguments).
        out_dir: The dataset is written to ``out_dir/continuation/`` and each episode, as it
            finishes, to the log ``out_dir/episodes.jsonl`` (the evaluation's own log).
        episodes: Budget over all levels; episode j runs at ``noise_levels[j % len(noise_levels)]``.
        noise_levels: ExplorationNoise levels in [0, 1] (ε-random on Discrete actions, Gaussian
            σ = level × half the range on Box actions); one must be above 0.
        seed: Fixes every x and episode seed.
        deterministic: The policy's own actions are deterministic (else sampled, seeded per episode).
        workers: Rollout worker processes (default: one per core).
        backend: ``"local"`` or ``"ray"``.
        progress: A progress bar per noise level.
        policy_key: Names the policy in the log and the dataset, so a rerun recognises its episodes;
            default: the SHA-256 of a policy file (an in-memory policy without a key is run afresh
            on every call).
        log_path: The episode log (default ``out_dir/episodes.jsonl``).
        stop_early: Stop as soon as :class:`EarlyStop` finds the policy failing nearly always or never, or
            (with ``evaluation_episodes``) failing too often for an AVF to pay for itself (then
            ``meta["early_stop"]`` says which and why, and the dataset holds the episodes run).
        evaluation_episodes: The episodes the evaluation will spend after the continuation data: with
            ``episodes``, the budget :class:`EarlyStop`'s "not rare for this budget" rule judges by.
        harder_starts: Where the domain declares harder starts (``harder_starts()`` of its wrapper) and
            ``env`` is an id, each is one more member of the family: the policy under test without noise on
            that harder P_X, θ = (1, 0), the agent under test itself. Off (the default): the noise levels alone.

    Returns:
        The dataset: x, θ = (progress 1, noise level), C, return and length of every episode, in
        episode order; ``meta["continuation"]`` records the settings it was made with.

    """
    levels = _check(episodes, noise_levels, seed)
    spec = env if isinstance(env, EnvSpec) else env_spec(env)
    identity, recognisable = _policy_identity(policy, policy_key)
    env_config = dict(spec.kwargs)
    probe = spec.make()
    wrapper = get_initial_condition_wrapper(probe)
    names = list(wrapper.initial_condition_names)
    harder = [dict(h) for h in wrapper.harder_starts()] if harder_starts and isinstance(spec.env_id, str) else []
    harder_specs = [dataclasses.replace(spec, kwargs={**env_config, **h}) for h in harder]
    settings = {"policy": identity, "env_id": spec.name, "env_config": env_config, "episodes": int(episodes),
                "noise_levels": list(levels), "seed": int(seed), "deterministic": bool(deterministic)}  # fmt: skip
    if harder:  # recorded only when there are some: data made before harder starts existed are reused as they are
        settings["harder_starts"] = harder
    budget = None if evaluation_episodes is None else int(episodes) + int(evaluation_episodes)
    if stop_early and budget is not None:  # the verdict depends on it: a dataset made under another is not reused
        settings["budget"] = budget
    directory = Path(out_dir) / CONTINUATION_DIR
    if recognisable and (directory / "meta.json").is_file():
        try:
            if read_meta(directory).get("continuation") == settings:
                probe.close()
                return FailureDataset.load(directory)
        except (OSError, ValueError):
            pass  # unreadable or another format: made again below (the log keeps the episodes already run)
    samplers = []
    for harder_spec in harder_specs:
        hard_env = harder_spec.make()
        samplers.append(get_initial_condition_wrapper(hard_env).sample_initial_conditions)
    xs, seeds, level_index = continuation_plan(wrapper.sample_initial_conditions, int(episodes), levels, int(seed),
                                               samplers)  # fmt: skip
    probe.close()
    member_levels = levels + (0.0,) * len(harder)  # a harder start runs the policy under test without noise
    failure = np.zeros(len(xs), dtype=bool)
    returns = np.zeros(len(xs))
    lengths = np.zeros(len(xs), dtype=np.int64)
    ran = np.zeros(len(xs), dtype=bool)
    rule = EarlyStop(levels, budget) if stop_early else None
    verdict: dict[str, Any] | None = None
    with EpisodeLog(Path(log_path) if log_path is not None else Path(out_dir) / "episodes.jsonl") as log:
        for i, rows, perfect_probe in _stages(level_index, levels, stop_early, len(harder)):
            if perfect_probe and failure[ran].any():
                continue  # a failure was seen: "never fails" cannot fire, and these rows run in their turn
            level, h = member_levels[i], i - len(levels)  # h >= 0: harder start h
            member_spec, change = (spec, {}) if h < 0 else (harder_specs[h], harder[h])
            factory = functools.partial(noisy_env, member_spec, level)
            config = {**env_config, **change, "exploration_noise": level}
            context = context_key(identity, spec.name, config, deterministic)
            phase = f"continuation/noise={level:g}" if h < 0 else f"continuation/harder-start={h}"
            with RolloutEngine(policy, factory, workers=workers, deterministic=deterministic, progress=False,
                               backend=backend) as engine:  # fmt: skip
                cached = CachedEngine(engine, log, context, progress)
                with cached.phase(phase, len(rows)):
                    for outcome in cached.run(xs[rows], seeds[rows]):
                        j = rows[outcome.index]
                        failure[j], returns[j], lengths[j] = outcome.failure, outcome.episode_return, outcome.length
                        ran[j] = True
                        if rule is not None and (verdict := rule.check(level_index, failure, ran)) is not None:
                            break  # the episodes not yet started are cancelled
            if verdict is not None:
                break
    theta = np.stack([theta_vector(1.0, member_levels[k], THETA_NAMES) for k in level_index])
    meta = {"env_id": spec.name, "env_config": env_config, "initial_condition_names": names,
            "theta_names": list(THETA_NAMES), "versions": versions(), "build": build(),
            "continuation": settings}  # fmt: skip
    if verdict is not None:
        meta["early_stop"] = verdict
    keep = ran if verdict is not None else np.ones(len(xs), dtype=bool)
    dataset = FailureDataset(x=xs[keep], theta=theta[keep], failure=failure[keep], meta=meta,
                             episode_return=returns[keep], length=lengths[keep],
                             timestep=np.flatnonzero(keep), env_index=level_index[keep])  # fmt: skip
    dataset.save(directory)
    return dataset


def _stages(
    level_index: np.ndarray, levels: tuple[float, ...], stop_early: bool, harder: int = 0
) -> list[tuple[int, np.ndarray, bool]]:
    """(member, rows, whether it is the "never fails" probe) in the order they run; with ``stop_early``, probes first.

    Members ``0 .. len(levels) - 1`` are the noise levels on P_X, the ``harder`` ones after them the harder
    starts. Without ``stop_early``: each member's rows in turn. With: the first :data:`NOISE_FREE_PROBE` rows
    without noise on P_X (the plain Monte Carlo draws :class:`EarlyStop`'s "fails nearly always" and "not rare
    for this budget" rules judge), then the first :data:`PERFECT_MIN_EPISODES` rows at the largest level (its
    "never fails" probe, skipped once any episode has failed), then every member's rows (those already run are
    answered from the log), level 0 and the largest first, the harder starts last.
    """
    by_level = [(i, np.flatnonzero(level_index == i)) for i in range(len(levels) + harder)]
    by_level = [(i, rows) for i, rows in by_level if len(rows)]
    if not stop_early:
        return [(i, rows, False) for i, rows in by_level]
    noisiest = int(np.argmax(levels))
    order = sorted(by_level, key=lambda item: (item[0] >= len(levels), item[0] >= len(levels) or levels[item[0]] != 0.0,
                                               item[0] != noisiest, item[0]))  # fmt: skip
    probes = [(i, rows[:NOISE_FREE_PROBE], False) for i, rows in by_level if i < len(levels) and levels[i] == 0.0]
    probes += [(i, rows[:PERFECT_MIN_EPISODES], True) for i, rows in by_level if i == noisiest]
    return probes + [(i, rows, False) for i, rows in order]


HOPELESS_P = 0.5
"""Stop when the policy fails nearly always: the one-sided 95 % Clopper-Pearson lower bound on its failure rate
(the continuation episodes without noise: plain Monte Carlo draws of the policy under test) is above this."""
HOPELESS_MIN_EPISODES = 20
"""... checked from this many episodes without noise on (after each one)."""
PERFECT_P = 0.05
"""Stop when the policy never fails: no continuation episode has failed, and the one-sided 95 % upper bound on
the failure rate at the largest noise level is below this, ``1 - 0.05 ** (1 / n) < PERFECT_P``, i.e. ``n >= 59``
failure-free episodes there."""
PERFECT_MIN_EPISODES = 59
NOISE_FREE_PROBE = 40
"""Continuation episodes without noise run first, before the "never fails" probe at the largest level: failures
that are not rare show there within a few dozen episodes, and the continuation stops before it costs more."""
NOT_RARE_FAILURES = 10
"""Stop when failures are not rare for the budget: the one-sided 95 % Clopper-Pearson lower bound on p (from the
continuation episodes without noise) times the evaluation's whole budget N (continuation + estimation episodes)
is at least this many failures. Plain Monte Carlo on N episodes then sees ≳ 10 failures, a ≈ ±60 % interval,
and an AVF fitted on continuation data cannot repay the continuation episodes it costs."""


class EarlyStop:
    """The sequential rule that ends continuation data early when an AVF cannot beat plain Monte Carlo.

    Every answer needs no AVF: when failures are common (p > :data:`HOPELESS_P` at 95 %), plain Monte Carlo
    estimates p to a relative error ≈ sqrt((1 - p) / (p T)) ≤ 1 / sqrt(T), better than any AVF could improve on;
    when, with a ``budget`` N, failures are not rare for it (the 95 % lower bound on p times N is at least
    :data:`NOT_RARE_FAILURES`), plain Monte Carlo on the estimation episodes is within a small factor of its
    width at the whole budget, which an AVF learnt from the rest of the continuation would have to beat
    several times over; when not even the noisiest member of the family fails (its failure rate <
    :data:`PERFECT_P` at 95 %), there is no failure to learn an AVF from, and plain Monte Carlo's bound on p
    (3.7 / T for no failure in T episodes) is the answer. The check after every episode is a sequential test
    at each threshold; the evaluation then estimates p on its own, fresh episodes, so the stopping decision
    does not bias the reported interval (docs/statistics.md, "Never worse than plain Monte Carlo").
    """

    def __init__(self, levels: tuple[float, ...], budget: int | None = None) -> None:
        self.levels = levels
        self.budget = budget
        self.zero = levels.index(0.0) if 0.0 in levels else None
        self.noisiest = int(np.argmax(levels))

    def check(self, level_index: np.ndarray, failure: np.ndarray, ran: np.ndarray) -> dict[str, Any] | None:
        """The verdict (``{"answer": "fails nearly always" | "never fails", "reason": ...}``) once the rule fires."""
        from scipy.stats import beta

        if self.zero is not None:
            at_zero = ran & (level_index == self.zero)
            n0, f0 = int(at_zero.sum()), int(failure[at_zero].sum())
            if n0 >= HOPELESS_MIN_EPISODES and f0 > 0 and float(beta.ppf(0.05, f0, n0 - f0 + 1)) > HOPELESS_P:
                low = float(beta.ppf(0.05, f0, n0 - f0 + 1))
                return {"answer": "fails nearly always", "episodes": int(ran.sum()), "failures_at_noise_0": [f0, n0],
                        "reason": f"the policy failed {f0} of {n0} continuation episodes without noise (95 % lower "
                                  f"bound on its failure rate {low:.2f} > {HOPELESS_P:g}): failures are not rare, so "
                                  "plain Monte Carlo estimates p well and an AVF has nothing to add"}  # fmt: skip
            if n0 >= HOPELESS_MIN_EPISODES and f0 > 0 and self.budget is not None:
                low = float(beta.ppf(0.05, f0, n0 - f0 + 1))
                if low * self.budget >= NOT_RARE_FAILURES:
                    return {"answer": "not rare for this budget", "episodes": int(ran.sum()),
                            "failures_at_noise_0": [f0, n0], "budget": int(self.budget),
                            "reason": f"the policy failed {f0} of {n0} continuation episodes without noise (95 % "
                                      f"lower bound on its failure rate {low:.3g}, {low * self.budget:.1f} failures "
                                      f"expected in the budget of {self.budget} episodes >= {NOT_RARE_FAILURES}): "
                                      "failures are not rare for this budget, so plain Monte Carlo on the "
                                      "estimation episodes is the answer"}  # fmt: skip
        at_max = ran & (level_index == self.noisiest)
        n_max = int(at_max.sum())
        if not failure[ran].any() and n_max >= PERFECT_MIN_EPISODES:
            high = 1.0 - 0.05 ** (1.0 / n_max)
            level = self.levels[self.noisiest]
            return {"answer": "never fails", "episodes": int(ran.sum()), "failures_at_largest_noise": [0, n_max],
                    "reason": f"none of {int(ran.sum())} continuation episodes failed, {n_max} of them at the largest "
                              f"noise level {level:g} (95 % upper bound on the failure rate there {high:.3f} < "
                              f"{PERFECT_P:g}): there is no failure to learn an AVF from"}  # fmt: skip
        return None


def unusable_reason(dataset: FailureDataset) -> str | None:
    """Why no AVF is fitted on continuation ``dataset`` (stopped early, no failures, nothing but failures), or None."""
    if isinstance(stop := dataset.meta.get("early_stop"), dict):
        return f"{stop['reason']}; the continuation data stopped after {stop['episodes']} episodes"
    n, failures = len(dataset), int(dataset.failure.sum())
    levels = ", ".join(f"{v:g}" for v in dataset.meta.get("continuation", {}).get("noise_levels", []))
    if failures == 0:
        return (
            f"none of the {n} continuation episodes failed, even under exploration noise (levels {levels}): "
            "there is no failure to learn an AVF from (a larger --continuation-episodes, or --data/--avf, gives one)"
        )
    if failures == n:
        return (
            f"all {n} continuation episodes failed, even at noise 0: the policy fails nearly always, so "
            "plain Monte Carlo estimates p well and an AVF has nothing to add"
        )
    return None
