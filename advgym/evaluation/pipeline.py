"""The whole evaluation of one policy, as ``advgym-evaluate`` runs it: find the inputs, fit the AVF, search, estimate.

:func:`resolve_inputs` reads what a training run directory (written by
:class:`~advgym.AVFDataCallback`) says about a policy file: the env id and wrapper configuration,
the training data, and, for a checkpoint listed in ``checkpoints/index.json``, its θ. :func:`evaluate`
then runs, through one resumable engine (:mod:`advgym.engine.episode_log`), the failure search (the
AVF adversary; prioritized replay with ``compare_replay``, VMC with ``compare_vmc``), the risk
estimation (the AVF estimator or, with ``estimator="adaptive"``, the stratified, staged one of
:mod:`advgym.estimation.stratified`; VMC beside it with ``compare_vmc``) or the ranking of the run's
checkpoints, and returns an :class:`Evaluation`
that :mod:`advgym.report.writer` writes out. Without training data or a given AVF it first makes
continuation data from the policy itself (:mod:`advgym.data.continuation`), whose episodes count in the
evaluation's cost (so it does, with ``harder_starts``, in place of a run's own training data, for the final
agent of a domain that declares harder starts); with an AVF that fails the quality gate
(:mod:`advgym.avf.quality`) the plain fixed-budget AVF estimate gives way to VMC on every estimation episode
(the adaptive estimator and the anytime-valid targets keep the AVF, their bounds holding for any AVF), and the
gate's message says which (:func:`~advgym.evaluation.estimate.method_key`).

Its parts live beside it: :mod:`~advgym.evaluation.settings` (the options), :mod:`~advgym.evaluation.result`
(what an evaluation produced), :mod:`~advgym.evaluation.estimate` (the estimation phase) and
:mod:`~advgym.evaluation.ranking` (``--mode select``).

Example:
    >>> from advgym.evaluation.pipeline import evaluate
    >>> from advgym.data.rundir import resolve_inputs  # doctest: +SKIP
    >>> inputs = resolve_inputs("runs/cartpole/model.zip")  # doctest: +SKIP
    >>> result = evaluate(inputs, out_dir="advgym-out/cartpole", episodes=500)  # doctest: +SKIP

"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

from advgym.avf.cache import avf_key, load_or_fit_avf
from advgym.avf.quality import avf_quality
from advgym.common.errors import SettingError
from advgym.common.hashing import file_sha256
from advgym.common.output_lock import output_lock
from advgym.data.continuation import (
    CONTINUATION_DIR,
    continuation_dataset,
    unusable_reason,
)
from advgym.data.dataset import FailureDataset, atomic_write_json
from advgym.data.rundir import EvaluationInputs
from advgym.data.zoo import build_policy, policy_identity
from advgym.engine.envs import EnvSpec, env_spec, get_initial_condition_wrapper
from advgym.engine.episode_log import CachedEngine, EpisodeLog, context_key
from advgym.engine.policies import detect_algorithm
from advgym.engine.sampling import check_initial_condition_names
from advgym.estimation import AdaptiveAVFEstimator, SplittingEstimator
from advgym.estimation.stratified import has_components
from advgym.evaluation.estimate import estimate_risk, estimation_path
from advgym.evaluation.ranking import check_selectable, rank_checkpoints
from advgym.evaluation.result import Evaluation, collect_episodes
from advgym.evaluation.settings import ESTIMATORS, PEER_ESTIMATORS, EvaluationSettings, rollout_engine
from advgym.search.adversaries import AVFAdversary, PrioritizedReplayAdversary, VMCAdversary
from advgym.wrappers.config import cut, shown
from advgym.wrappers.features import FeatureMap

__all__ = ["evaluate"]

EPISODE_LOG = "episodes.jsonl"
AVF_DIR = "avf"
AVF_DATA_FILE = "avf-data.json"
"""Beside ``avf/``: its key (:func:`advgym.avf.cache.avf_key`); a rerun reuses it only under the same key."""


def _env_spec(inputs: EvaluationInputs) -> EnvSpec:
    """The env the inputs name, with who named it (a data file may not choose code)."""
    return EnvSpec(env_id=inputs.env_id, kwargs=inputs.env_config, source=inputs.env_source)


def _make_env(inputs: EvaluationInputs) -> Any:
    try:
        return _env_spec(inputs).make()
    except TypeError as e:  # gym.make(**config) with a keyword the env does not take
        reason = str(e).split(" was raised from the environment creator")[0]  # gym.make then repeats the config
        raise ValueError(
            f"env {inputs.env_id} does not accept the configuration {shown(inputs.env_config)}: {cut(reason)}"
        ) from e


def _saved_avf_key(out_dir: Path) -> str | None:
    """The cache key (:func:`advgym.avf.cache.avf_key`) a previous run saved beside its AVF, if any."""
    try:
        saved = json.loads((out_dir / AVF_DATA_FILE).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    key = saved.get("avf_key") if isinstance(saved, dict) else None
    return key if isinstance(key, str) else None


def _check_harder_starts(inputs: EvaluationInputs, wrapper: Any, settings: EvaluationSettings) -> None:
    """Refuse ``harder_starts`` where it would change nothing, before any episode runs.

    With ``harder_starts`` (``--harder-starts``) the final agent's AVF is fitted on continuation data that
    include the domain's harder starts (:mod:`advgym.data.continuation`), in place of its run's training data:
    a training run's episodes are its agents under their own exploration (SB3 samples actions while it trains),
    which may fail in another way than the final agent does. A given AVF or dataset, a checkpoint's θ and
    ``--mode select``'s ranking of checkpoints use the training data, and a domain may declare no harder
    starts: the option would be silently ignored there, so it is refused. Off by default: on the committed
    InvertedDoublePendulum PPO its interval was wider than plain Monte Carlo's at the default budget.
    """
    if not settings.harder_starts:
        return
    ignored = [
        (inputs.avf_path is not None, "a given AVF is used as it is"),
        (inputs.data_given, "a given dataset is used as it is"),
        (inputs.theta is not None, "a checkpoint's θ needs its run's training data"),
        (settings.mode == "select", "{mode} select ranks checkpoints on their run's training data"),
        (not wrapper.harder_starts(), f"{inputs.env_id} declares no harder starts"),
    ]
    for applies, why in ignored:
        if applies:
            raise SettingError(f"{{harder_starts}} would change nothing here: {why}; leave it out", "harder_starts",
                               *(["mode"] if "{mode}" in why else []))  # fmt: skip


def _obtain_avf(
    inputs: EvaluationInputs,
    dataset: FailureDataset | None,
    out_dir: Path,
    settings: EvaluationSettings,
    feature_map: FeatureMap,
    progress: bool,
) -> tuple[Any, dict[str, Any]]:
    """Return the AVF to use: ``--avf``, else the one a previous run of this evaluation saved, else cached or fitted.

    A fitted AVF learns from the env's declared ``feature_map``. A saved or cached AVF is reused only under
    the same key (:func:`advgym.avf.cache.avf_key`: the data, the trainer's settings, the feature map
    among them, and the advgym version).
    """
    from advgym.avf.model import AVF
    from advgym.avf.trainer import AVFTrainer

    arch, device = settings.arch, settings.device
    if inputs.avf_path is not None:
        return AVF.load(inputs.avf_path, device=device), {"source": "given", "path": str(inputs.avf_path)}
    if dataset is None or inputs.data_dir is None:
        raise ValueError(
            f"no training data for {inputs.policy} (no dataset/ in its run directory) and no AVF given; "
            "pass --data DIR (a FailureDataset) or --avf DIR"
        )
    trainer = AVFTrainer(arch, seed=0, device=device, progress=progress, feature_map=feature_map)
    key = avf_key(inputs.data_dir, trainer)
    saved = out_dir / AVF_DIR
    if (saved / "avf.json").is_file() and _saved_avf_key(out_dir) == key:
        return AVF.load(saved, device=device), {"source": "resumed", "path": str(saved), "key": key}
    return load_or_fit_avf(inputs.data_dir, dataset, trainer, device=device)


def evaluate(
    inputs: EvaluationInputs,
    out_dir: str | os.PathLike[str],
    settings: EvaluationSettings | None = None,
    *,
    progress: bool = True,
) -> Evaluation:
    """Run the evaluation ``settings.mode`` of ``inputs.policy``; episodes are logged to ``out_dir/episodes.jsonl``.

    Running it again with the same arguments answers the logged episodes from the log and gives
    the same result as one uninterrupted run.

    Args:
        inputs: From :func:`resolve_inputs`.
        out_dir: Output directory (the episode log and the AVF used are kept there).
        settings: What to run and how (default: :class:`EvaluationSettings`' defaults).
        progress: Show progress bars.

    Raises:
        OutputInUseError: another evaluation is writing to ``out_dir`` (see :mod:`advgym.common.output_lock`).

    """
    with output_lock(out_dir) as out:
        return _evaluate(inputs, out, EvaluationSettings() if settings is None else settings, progress)


def _evaluate(inputs: EvaluationInputs, out: Path, settings: EvaluationSettings, progress: bool) -> Evaluation:
    episodes = settings.budget(inputs.env_id)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    env = _make_env(inputs)
    wrapper = get_initial_condition_wrapper(env)
    names = tuple(wrapper.initial_condition_names)
    algorithm = detect_algorithm(inputs.policy)
    # Before any fitting: a mismatch is the user's first thing to hear.
    policy = build_policy(inputs.policy, env, deterministic=settings.deterministic, device=settings.device,
                          zoo=inputs.zoo)  # fmt: skip
    if (settings.workers or os.cpu_count() or 1) > 1 or settings.backend != "local":
        env_spec(env)  # an env worker processes cannot rebuild is refused now, not after the continuation episodes
    if settings.mode == "select":  # before the continuation episodes and the AVF: select needs the run's checkpoints
        check_selectable(inputs)
    _check_harder_starts(inputs, wrapper, settings)
    if settings.estimator == "ams" and episodes < (least := SplittingEstimator().minimum_episodes()):
        raise SettingError(
            f"{{estimator}} ams needs {{episodes}} >= {least}: its first level runs all {least} "
            f"particles before any moves, so a cap of {episodes} cannot hold",
            "estimator",
            "episodes",
        )
    if settings.estimator == "adaptive" and not has_components(wrapper):
        raise SettingError(
            f"{{estimator}} adaptive stratifies by the components of P_X (the wrapper's sample_components), and "
            f"{inputs.env_id} with {inputs.env_config} names none; use {{estimator}} avf",
            "estimator",
        )
    if settings.estimator == "adaptive":  # refused before any fitting: every stage needs an episode per component
        design = AdaptiveAVFEstimator(None)
        strata = design.component_names(wrapper.sample_components, settings.seed)
        least = design.minimum_episodes(len(strata))
        if episodes < least:
            raise SettingError(
                f"{{estimator}} adaptive needs {{episodes}} >= {least} on {inputs.env_id}: each of its {design.stages} "
                f"stages runs at least one episode in each of P_X's {len(strata)} components ({', '.join(strata)}); "
                f"got {episodes}",
                "estimator",
                "episodes",
            )
    # What the episodes depend on about the policy: its file, and rl-zoo3's observation statistics.
    identity = policy_identity(inputs.policy, inputs.zoo)
    dataset, data_dir, continuation, no_avf = None, inputs.data_dir, 0, None
    if data_dir is not None and settings.harder_starts:
        data_dir = None  # the run's own training data give way to continuation data with harder starts
    if data_dir is None and inputs.avf_path is None:  # nothing to learn the AVF from: make continuation data
        t = time.perf_counter()
        dataset = continuation_dataset(policy, _env_spec(inputs), out,
                                       episodes=int(settings.continuation_episodes), seed=settings.seed,
                                       deterministic=settings.deterministic, workers=settings.workers,
                                       backend=settings.backend, progress=progress, policy_key=identity,
                                       stop_early=True, evaluation_episodes=episodes,
                                       harder_starts=settings.harder_starts)  # fmt: skip
        data_dir, continuation = out / CONTINUATION_DIR, len(dataset)
        no_avf = unusable_reason(dataset)
        timings["continuation_s"] = time.perf_counter() - t
    elif data_dir is not None:
        dataset = FailureDataset.load(data_dir)
        check_initial_condition_names(dataset.initial_condition_names, names, f"the dataset {data_dir}")
    if settings.compare_replay and dataset is None and settings.mode in ("search", "both"):
        raise ValueError(
            f"prioritized replay replays the failures of {inputs.policy}'s training data, and an AVF was given "
            "without data; pass --data DIR or drop prioritized-replay from --compare"
        )
    recorded = {**dataclasses.asdict(settings), "episodes": episodes}
    if settings.estimator == "avf":
        del recorded["estimator"]  # recorded when chosen: the default's report.json reads as before the option
    result = Evaluation(
        inputs, recorded, out, algorithm, file_sha256(inputs.policy), names, wrapper.sample_initial_conditions
    )
    result.wrapper = wrapper
    if dataset is not None:
        result.dataset_info = {"path": str(data_dir), "episodes": len(dataset),
                               "failures": int(dataset.failure.sum()), "meta": dataset.meta,
                               "source": "continuation" if continuation else "training"}  # fmt: skip
    timings["setup_s"] = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    if no_avf is not None:  # the policy fails nearly always or never: plain Monte Carlo answers, no AVF
        if settings.mode == "select":
            raise ValueError(f"--mode select ranks checkpoints by AVF estimates, and no AVF can be fitted: {no_avf}")
        if settings.estimator == "cem-avf" and settings.mode != "search":
            raise ValueError(f"--method cem-avf steers cross-entropy by the AVF, and no AVF can be fitted: {no_avf}; "
                             "--method cem runs it from P_X")  # fmt: skip
        result.avf_info = {"source": "none", "reason": no_avf}
        answer = "Failure search and p are plain Monte Carlo (VMC)"
        if settings.estimator in PEER_ESTIMATORS:  # cem and ams need no AVF: they run as asked
            answer = f"Failure search is plain Monte Carlo (VMC), and p is {ESTIMATORS[settings.estimator]}'s"
        result.avf_quality = {"decision": "none", "reason": no_avf,
                              "message": f"No AVF was fitted: {no_avf}. {answer} on the evaluation's own "
                                         "episodes."}  # fmt: skip
    else:  # every mode uses the AVF: search and estimation with it, selection ranks by its estimates
        t = time.perf_counter()
        avf_inputs = dataclasses.replace(inputs, data_dir=data_dir)
        feature_map = wrapper.avf_feature_map()
        avf, info = _obtain_avf(avf_inputs, dataset, out, settings, feature_map, progress)
        avf.check_compatible(names, inputs.env_id, feature_map)
        timings["avf_s"] = time.perf_counter() - t
        result.avf, result.avf_info = avf, info
        result.avf_quality = avf_quality(getattr(avf, "fit_report", None), estimation_path(settings))
        if info["source"] != "resumed":
            avf.save(out / AVF_DIR)  # a rerun of this evaluation on the same data uses exactly this AVF
            atomic_write_json(out / AVF_DATA_FILE, {"avf_key": info.get("key")})
    with EpisodeLog(out / EPISODE_LOG) as log:
        if settings.mode == "select":
            rank_checkpoints(result, policy, env, log, settings, episodes, progress)
        else:
            context = context_key(identity, inputs.env_id, inputs.env_config, settings.deterministic)
            with rollout_engine(policy, env, settings) as engine:
                cached = CachedEngine(engine, log, context, progress)
                if settings.mode in ("search", "both"):
                    _search(result, cached, dataset, episodes, settings)
                if settings.mode in ("estimate", "both"):
                    estimate_risk(result, cached, episodes, settings)
                collect_episodes(result, cached)
    result.timings.update(timings)
    result.timings["total_s"] = time.perf_counter() - start
    spent = sum(len(outcomes) for outcomes in result.records.values())
    result.cost = {"continuation_episodes": continuation, "evaluation_episodes": spent,
                   "total_episodes": continuation + spent}  # fmt: skip
    # report.json's "avf" block says what the AVF cost and what the gate decided.
    result.avf_info.update({"cost": result.cost, "quality": result.avf_quality})
    return result


def _search(
    result: Evaluation,
    cached: CachedEngine,
    dataset: FailureDataset | None,
    episodes: int,
    settings: EvaluationSettings,
) -> None:
    adversaries: list[Any] = [VMCAdversary()] if result.avf is None else [AVFAdversary(result.avf)]
    if settings.compare_replay and dataset is not None and result.avf is not None:
        adversaries.append(PrioritizedReplayAdversary(dataset))
    if settings.compare_vmc and result.avf is not None:
        adversaries.append(VMCAdversary())
    for adversary in adversaries:
        t = time.perf_counter()
        with cached.phase(f"search/{adversary.name}", episodes):
            search = adversary.search(cached.engine.policy, cached.env, max_episodes=episodes, seed=settings.seed,
                                      theta=result.inputs.theta, progress=False, engine=cached)  # fmt: skip
        result.search[adversary.name] = search
        result.timings[f"search/{adversary.name}_s"] = time.perf_counter() - t
