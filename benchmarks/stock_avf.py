"""Does an AVF learn from stock highway-env scenes? Held-out AUC on continuation data, raw x against the scene features.

Stock ``highway-fast-v0``'s x lists 20 vehicles in spawn order (lane indices, absolute positions, IDM
parameters); :class:`~advgym.wrappers.features.DrivingSceneFeatures` describes the same scene from the ego:
the nearest vehicles per lane, their gaps and closing speeds. For each policy this makes the continuation
data ``advgym-evaluate`` would make (1,000 episodes, seed 0, the policy under exploration noise 0 … 0.5,
without stopping early), once and resumably, then fits the AVF as ``advgym-evaluate`` does
(``AVFTrainer(arch, seed=s)``: a random, failure-stratified 10 % held out) on x and on the features, for the
paper's MLP and its DND, and reports the held-out AUC with its standard error (Hanley & McNeil 1982) for
split seed 0 (the protocol ``advgym-evaluate`` uses) and the mean and range over split seeds 0 … 4.

    python benchmarks/stock_avf.py data --case highway-fast-dqn-12k   # ≈ 15 min on one loaded core
    python benchmarks/stock_avf.py fit --case highway-fast-dqn-12k    # ≈ 5 min: results/stock_avf_<case>.json
    python benchmarks/stock_avf.py table                              # benchmarks/results/stock_avf.md

Where 1,000 continuation episodes do not fit the time available (an episode took 5–16 s on the shared
machine these numbers were made on), ``labelled`` makes the data from episodes already run instead: the
policy's own noise-free episodes on P_X, from plain Monte Carlo on the stock env
(``benchmarks/results/stock_envs_<case>_mc.jsonl``: each x is the scene the stock env's reset builds from
the episode's seed, read back without running it) and from the episode log of its ``advgym-evaluate`` run
(``runs/stock_envs_<case>/episodes.jsonl``, written by ``python benchmarks/stock_envs.py evaluate``), and
``fit --cv`` reports only the pooled out-of-fold AUC of a 5-fold cross-validation (each fold's AVF fitted as
``advgym-evaluate`` fits it, then asked about the fold it never saw).

    python benchmarks/stock_avf.py labelled --case highway-fast-dqn-12k
    python benchmarks/stock_avf.py fit --case highway-fast-dqn-12k --cv
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
CASES = {
    "highway-fast-dqn": "examples/agents/highway_fast_dqn_s0/model.zip",  # the 8,000-step checkpoint
    "highway-fast-dqn-12k": "examples/agents/highway_fast_dqn_12k_s0/model.zip",
}
ENV = "highway-fast-v0"
EPISODES = 1000
SPLIT_SEEDS = range(5)


def _data_dir(case: str) -> Path:
    return ROOT / "runs" / f"stock_avf_{case}"


def make_data(case: str, workers: int) -> Any:
    """The continuation data of the case's policy on stock highway-fast-v0 (resumable through its episode log)."""
    from advgym.data.continuation import continuation_dataset
    from advgym.engine.envs import EnvSpec

    start = time.time()
    data = continuation_dataset(ROOT / CASES[case], EnvSpec(env_id=ENV), _data_dir(case), episodes=EPISODES,
                                seed=0, workers=workers, progress=False)  # fmt: skip
    noise = data.theta[:, 1]
    by_level = {f"{v:g}": [int(data.failure[noise == v].sum()), int((noise == v).sum())] for v in np.unique(noise)}
    print(f"{case}: {len(data)} episodes, {int(data.failure.sum())} failures, by noise level {by_level} "
          f"({time.time() - start:.0f} s)")  # fmt: skip
    return data


def labelled(case: str) -> Any:
    """The noise-free P_X episodes of the case already run (stock-env Monte Carlo, its evaluation log) as a dataset."""
    import gymnasium as gym

    from advgym.data.dataset import FailureDataset
    from advgym.data.theta import THETA_NAMES
    from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper

    wrapper = get_initial_condition_wrapper(EnvSpec(env_id=ENV).make())
    stock = gym.make(ENV)
    xs, failures, sources = [], [], []
    mc = RESULTS / f"stock_envs_{case}_mc.jsonl"
    for line in mc.read_text().splitlines() if mc.exists() else []:
        episode = json.loads(line)
        stock.reset(seed=int(episode["seed"]))
        xs.append(wrapper.scene_of(stock))  # type: ignore[attr-defined]
        failures.append(bool(episode["failure"]))
        sources.append(0)
    log = ROOT / "runs" / f"stock_envs_{case}" / "episodes.jsonl"
    for line in log.read_text().splitlines() if log.exists() else []:
        episode = json.loads(line)
        phase = str(episode.get("phase", ""))
        if phase in ("continuation/noise=0", "estimate/vmc", "estimate/safeguard-vmc", "search/vmc"):
            xs.append(np.asarray(episode["initial_condition"], dtype=np.float64))
            failures.append(bool(episode["failure"]))
            sources.append(1)
    n = len(xs)
    data = FailureDataset(x=np.array(xs), theta=np.tile([1.0, 0.0], (n, 1)), failure=np.array(failures),
                          env_index=np.array(sources),
                          meta={"env_id": "advgym/StockHighway-v0", "env_config": wrapper.config(),  # type: ignore[attr-defined]
                                "initial_condition_names": list(wrapper.initial_condition_names),  # type: ignore[attr-defined]
                                "theta_names": list(THETA_NAMES),
                                "source": "noise-free P_X episodes: env_index 0 = Monte Carlo on the stock env, "
                                          "1 = the advgym-evaluate run's log"})  # fmt: skip
    data.save(_data_dir(case) / "labelled")
    print(f"{case}: {n} labelled episodes, {int(data.failure.sum())} failures "
          f"({sources.count(0)} from Monte Carlo, {sources.count(1)} from the evaluation's log)")  # fmt: skip
    return data


def cross_validated(data: Any, arch: str, feature_map: Any, folds: int = 5) -> dict[str, Any]:
    """Pooled out-of-fold AUC: each fold predicted by an AVF fitted, as advgym-evaluate fits one, on the others."""
    from advgym.avf.trainer import AVFTrainer, roc_auc

    rng = np.random.default_rng(0)
    fold = np.empty(len(data), dtype=int)
    for label in (False, True):  # stratified by failure
        rows = rng.permutation(np.flatnonzero(data.failure == label))
        fold[rows] = np.arange(len(rows)) % folds
    predicted = np.zeros(len(data))
    for k in range(folds):
        avf = AVFTrainer(arch, seed=k, feature_map=feature_map).fit(data.subset(np.flatnonzero(fold != k)))
        test = np.flatnonzero(fold == k)
        predicted[test] = avf.predict(data.x[test], data.theta[test])
    auc = roc_auc(data.failure, predicted)
    assert auc is not None
    n1 = int(data.failure.sum())
    return {"auc": auc, "auc_se": auc_standard_error(auc, n1, len(data) - n1), "folds": folds}


def auc_standard_error(auc: float, n_failures: int, n_successes: int) -> float:
    """Hanley & McNeil (1982), eq. 2: the standard error of an AUC from n₁ failures and n₀ successes."""
    q1, q2 = auc / (2 - auc), 2 * auc**2 / (1 + auc)
    var = (auc * (1 - auc) + (n_failures - 1) * (q1 - auc**2) + (n_successes - 1) * (q2 - auc**2)) / (
        n_failures * n_successes
    )
    return float(np.sqrt(max(var, 0.0)))


def fit(case: str, cv: bool = False, archs: tuple[str, ...] = ("mlp", "dnd")) -> dict[str, Any]:
    """Held-out AUC and log-loss of the MLP and the DND, on x and on the scene features, over the split seeds.

    With ``cv``: on the ``labelled`` data, the pooled 5-fold out-of-fold AUC as well.
    """
    import gymnasium as gym

    from advgym.avf.trainer import AVFTrainer
    from advgym.data.dataset import FailureDataset
    from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper

    data = FailureDataset.load(_data_dir(case) / ("labelled" if cv else "continuation"))
    wrapper = get_initial_condition_wrapper(EnvSpec(env_id=ENV).make())
    assert isinstance(wrapper, gym.Wrapper)
    features = wrapper.avf_feature_map()
    noise = data.theta[:, 1]
    rows: list[dict[str, Any]] = []
    record = {"case": case, "policy": CASES[case], "env": ENV, "data": "labelled" if cv else "continuation",
              "episodes": len(data), "failures": int(data.failure.sum()),
              "failures_at_noise_0": [int(data.failure[noise == 0].sum()), int((noise == 0).sum())],
              "features": features.record(), "rows": rows}  # fmt: skip

    def save() -> None:  # after every row, so a stopped run keeps the rows it finished
        (RESULTS / f"stock_avf_{case}.json").write_text(json.dumps(record, indent=2) + "\n")

    for arch in archs:
        for inputs, feature_map in (("x", None), ("scene features", features)):
            if cv:  # few episodes: the pooled out-of-fold AUC alone (a 10 % held-out part would hold a handful)
                rows.append(
                    {"arch": arch, "inputs": inputs, "cross_validated": cross_validated(data, arch, feature_map)}
                )
                result = rows[-1]["cross_validated"]
                print(f"{case} {arch} on {inputs}: 5-fold out-of-fold AUC {result['auc']:.3f} ± {result['auc_se']:.3f}",
                      flush=True)  # fmt: skip
                save()
                continue
            fits = []
            for seed in SPLIT_SEEDS:
                report = AVFTrainer(arch, seed=seed, feature_map=feature_map).fit(data).fit_report
                assert report is not None and report.held_out_auc is not None
                n1 = report.held_out_failures
                se = auc_standard_error(report.held_out_auc, n1, report.n_held_out - n1)
                fits.append({"seed": seed, "auc": report.held_out_auc, "auc_se": se,
                             "log_loss": report.held_out_log_loss, "constant_log_loss": report.base_rate_log_loss,
                             "held_out": report.n_held_out, "held_out_failures": n1})  # fmt: skip
            aucs = [f["auc"] for f in fits]
            rows.append({"arch": arch, "inputs": inputs, "fits": fits, "auc_seed0": fits[0]["auc"],
                         "auc_seed0_se": fits[0]["auc_se"], "auc_mean": float(np.mean(aucs)),
                         "auc_min": float(min(aucs)), "auc_max": float(max(aucs))})  # fmt: skip
            print(f"{case} {arch} on {inputs}: held-out AUC {fits[0]['auc']:.3f} ± {fits[0]['auc_se']:.3f} "
                  f"(seed 0), mean {np.mean(aucs):.3f} [{min(aucs):.3f}, {max(aucs):.3f}]", flush=True)  # fmt: skip
            save()
    return record


def table() -> str:
    lines = ["| policy | data (failures / episodes; at noise 0) | AVF | on | held-out AUC, split seed 0 "
             "(± 1 s.e.) | mean [min, max] over split seeds 0-4 | 5-fold out-of-fold AUC (± 1 s.e.) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for case in CASES:
        path = RESULTS / f"stock_avf_{case}.json"
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        f0, n0 = r["failures_at_noise_0"]
        for row in r["rows"]:
            cv = row.get("cross_validated")
            cv_text = "—" if cv is None else f"{cv['auc']:.3f} ± {cv['auc_se']:.3f}"
            held = "—" if "auc_seed0" not in row else f"{row['auc_seed0']:.3f} ± {row['auc_seed0_se']:.3f}"
            spread = "—" if "auc_mean" not in row else (f"{row['auc_mean']:.3f} [{row['auc_min']:.3f}, "
                                                         f"{row['auc_max']:.3f}]")  # fmt: skip
            lines.append(
                f"| `{r['policy']}` | {r.get('data', 'continuation')}: {r['failures']} / {r['episodes']}; "
                f"{f0} / {n0} | {row['arch']} | {row['inputs']} | {held} | {spread} | {cv_text} |"
            )
    text = "\n".join(lines) + "\n"
    (RESULTS / "stock_avf.md").write_text(text)
    print(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("data", "labelled", "fit", "table"))
    parser.add_argument("--cv", action="store_true", help="fit on the labelled data, with 5-fold cross-validation")
    parser.add_argument("--case", choices=tuple(CASES))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--archs", default="mlp,dnd", help="the AVF architectures to fit, comma-separated")
    args = parser.parse_args()
    if args.what == "table":
        table()
    elif args.case is None:
        parser.error("--case is required for data and fit")
    elif args.what == "data":
        make_data(args.case, args.workers)
    elif args.what == "labelled":
        labelled(args.case)
    else:
        fit(args.case, args.cv, tuple(args.archs.split(",")))


if __name__ == "__main__":
    main()
