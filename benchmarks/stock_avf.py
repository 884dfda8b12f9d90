"""Does an AVF learn from stock highway-env scenes? Held-out AUC on continuation data, raw x against scene features.

Stock ``highway-fast-v0``'s x lists 20 vehicles in spawn order (lane indices, absolute positions, IDM
parameters). Two feature maps describe the same scene from the ego, whatever order x lists the vehicles in:
:class:`~advgym.wrappers.features.DrivingSceneFeatures` (``driving-scene``: the nearest vehicle per lane
ahead and behind, gaps and closing speeds; the one the domain declares) and
:class:`~advgym.wrappers.features.LaneSceneFeatures` (``driving-lanes``: every lane within two of the ego's,
its first three vehicles ahead and the one behind, their IDM parameters, and the lane's density).

For each policy this makes the continuation data ``advgym-evaluate`` would make (1,000 episodes, seed 0,
the policy under exploration noise 0 … 0.5, without stopping early), once and resumably (its episode log),
then fits the AVF as ``advgym-evaluate`` does (``AVFTrainer(arch, seed=s, feature_map=...)``: a random,
failure-stratified 10 % held out) on x and on each map, for the paper's MLP and its DND. It reports the
held-out AUC with its standard error (Hanley & McNeil 1982) for split seed 0 (the protocol
``advgym-evaluate`` uses), the mean and range over split seeds 0 … 4, and the pooled out-of-fold AUC of a
5-fold cross-validation, over all episodes and over the noise-free ones alone (the agent under test: how
well the scene, not the noise level, ranks its failures).

    python benchmarks/stock_avf.py speed --case highway-fast-dqn-12k    # where an episode's time goes
    python benchmarks/stock_avf.py data --case highway-fast-dqn-12k     # 17 min on one loaded core
    python benchmarks/stock_avf.py fit --case highway-fast-dqn-12k      # 12 min: results/stock_avf_<case>.json
    python benchmarks/stock_avf.py anatomy --case highway-fast-dqn-12k  # how the noise-free failures happen
    python benchmarks/stock_avf.py table                                # benchmarks/results/stock_avf.md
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


def speed(case: str, episodes: int) -> dict[str, Any]:
    """Where a noise-free episode's time goes: the stock env against the domain, per step (reset, policy, env step).

    Both run the same stock scenes (the domain from the x the stock reset built) with the policy as the
    evaluation loads it, in this process: the numbers are per CPU-second-ish wall time on this machine.
    """
    import gymnasium as gym

    from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
    from advgym.engine.policies import load_policy

    policy = load_policy(str(ROOT / CASES[case]))
    domain = EnvSpec(env_id=ENV).make()  # importing the domain registers highway-env's ids
    stock = gym.make(ENV)
    wrapper = get_initial_condition_wrapper(domain)
    policy(stock.reset(seed=0)[0])  # the model loads on its first call: not an episode's cost
    result: dict[str, Any] = {"case": case, "episodes": episodes}
    for name in ("stock", "domain"):
        clock = {"reset": 0.0, "policy": 0.0, "step": 0.0}
        steps = 0
        for seed in range(episodes):
            start = time.perf_counter()
            obs, _ = stock.reset(seed=seed)
            if name == "domain":  # the scene the stock reset built; the domain's own reset is what is timed
                x = wrapper.scene_of(stock)
                start = time.perf_counter()
                obs, _ = domain.reset(seed=seed, options={"initial_condition": x})
            env = stock if name == "stock" else domain
            clock["reset"] += time.perf_counter() - start
            done = False
            while not done:
                start = time.perf_counter()
                action = policy(obs)
                clock["policy"] += time.perf_counter() - start
                start = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action)
                clock["step"] += time.perf_counter() - start
                steps += 1
                done = terminated or truncated
        per_episode = sum(clock.values()) / episodes
        result[name] = {"steps": steps, "s_per_episode": per_episode,
                        **{f"ms_per_step_{k}": 1e3 * v / steps for k, v in clock.items() if k != "reset"},
                        "ms_per_reset": 1e3 * clock["reset"] / episodes}  # fmt: skip
        print(f"{case} on the {name} env: {per_episode:.2f} s per episode ({steps / episodes:.1f} steps; reset "
              f"{result[name]['ms_per_reset']:.0f} ms, policy {result[name]['ms_per_step_policy']:.2f} ms/step, "
              f"env {result[name]['ms_per_step_step']:.1f} ms/step)", flush=True)  # fmt: skip
    # The domain's observation is highway-env's Kinematics computed without pandas: the same numbers, cheaper.
    from highway_env.envs.common.observation import KinematicObservation

    observation = domain.unwrapped.observation_type  # type: ignore[attr-defined]
    for key, label, observe in (("highway_env", "highway-env's", lambda: KinematicObservation.observe(observation)),
                                ("domain", "the domain's", observation.observe)):  # fmt: skip
        start = time.perf_counter()
        for _ in range(200):
            observe()
        result[f"ms_per_observation_{key}"] = ms = 5.0 * (time.perf_counter() - start)  # 1e3 ms / 200 calls
        print(f"{label} Kinematics observation: {ms:.2f} ms", flush=True)
    (RESULTS / f"stock_avf_speed_{case}.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


PERTURBATIONS = {
    "far": "every vehicle more than 200 m ahead of the ego moved along the road by N(0, 1 m)",
    "positions": "every vehicle moved along the road by N(0, 0.1 m)",
    "delta": "every vehicle's IDM exponent moved by U(-0.02, 0.02) (stock range 3.5-4.5)",
}


def anatomy(case: str, scenes: int, repeats: int = 2) -> dict[str, Any]:
    """How the noise-free failures happen, and whether they are a stable function of the initial scene.

    Replays the first ``scenes`` noise-free continuation episodes (x and seed from the episode log; the
    replay must give the logged outcome), records the crash step, the vehicle hit (its place and lane in
    the initial scene) and the ego's last action; then reruns each scene ``repeats`` times under each of
    :data:`PERTURBATIONS` and counts how often the outcome flips. A failure that flips when vehicles the
    ego cannot yet see move by a metre is decided during the episode, not by the scene as the AVF sees it.
    """
    from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
    from advgym.engine.policies import load_policy

    policy = load_policy(str(ROOT / CASES[case]))
    env = EnvSpec(env_id=ENV).make()
    names = list(get_initial_condition_wrapper(env).initial_condition_names)
    index = {n: i for i, n in enumerate(names)}
    slots = sorted({int(n.split(":")[0][3:]) for n in names if n.startswith("car")})
    position = np.array([index[f"car{k}:x"] for k in slots])
    delta = np.array([index[f"car{k}:delta"] for k in slots])
    logged = [json.loads(line) for line in (_data_dir(case) / "episodes.jsonl").read_text().splitlines()]
    logged = [e for e in logged if e["phase"] == "continuation/noise=0"][:scenes]
    rng = np.random.default_rng(0)

    def run(x: np.ndarray, seed: int) -> dict[str, Any]:
        obs, _ = env.reset(seed=seed, options={"initial_condition": x})
        inner: Any = env.unwrapped
        ego = inner.vehicle
        others = [v for v in inner.road.vehicles if v is not ego]
        steps, action, done, info = 0, None, False, {}
        while not done:
            action = int(policy(obs))
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
        out: dict[str, Any] = {"failure": bool(info.get("crashed")), "length": steps}
        hit = [k for k, v in enumerate(others) if v.crashed]
        if out["failure"] and hit:
            k = slots[hit[0]]
            out.update({"hit_slot": k, "hit_gap0": float(x[index[f"car{k}:x"]] - x[index["ego:x"]]),
                        "hit_lane_offset0": int(np.rint((x[index[f"car{k}:y"]] - x[index["ego:y"]]) / 4.0)),
                        "hit_ahead_at_crash": bool(others[hit[0]].position[0] > ego.position[0]),
                        "last_action_lane_change": action in (0, 2),
                        "ego_speed_at_crash": float(ego.speed)})  # fmt: skip
        return out

    episodes = []
    for e in logged:
        x = np.asarray(e["initial_condition"], dtype=np.float64)
        base = run(x, int(e["seed"]))
        if (base["failure"], base["length"]) != (bool(e["failure"]), int(e["length"])):
            raise RuntimeError(f"episode {e['episode']} did not replay as logged")
        flips: dict[str, list[bool]] = {}
        for kind in PERTURBATIONS:
            flips[kind] = []
            for _ in range(repeats):
                y = x.copy()
                if kind == "far":
                    far = (x[position] - x[index["ego:x"]]) > 200.0
                    y[position[far]] += rng.normal(0.0, 1.0, int(far.sum()))
                elif kind == "positions":
                    y[position] += rng.normal(0.0, 0.1, len(position))
                else:
                    y[delta] += rng.uniform(-0.02, 0.02, len(delta))
                flips[kind].append(run(y, int(e["seed"]))["failure"] != base["failure"])
        episodes.append({**base, "flips": flips})
        print(f"{len(episodes)}/{len(logged)}: {base} flips {flips}", flush=True)
    record = {"case": case, "scenes": len(episodes), "repeats": repeats, "perturbations": PERTURBATIONS,
              "summary": anatomy_summary(episodes), "episodes": episodes}  # fmt: skip
    print(json.dumps(record["summary"], indent=1))
    (RESULTS / f"stock_avf_anatomy_{case}.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def anatomy_summary(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Crash steps and partners, flip rates (Wilson 95 %) and the AUC of the perturbed reruns as a predictor.

    The last is a ceiling of sorts: a predictor that cannot tell a scene from its perturbations ranks at
    best as the perturbed reruns' failure share does (its AUC against the logged outcome, with its
    Hanley-McNeil standard error).
    """
    from advgym.avf.trainer import roc_auc

    failures = [e for e in episodes if e["failure"]]
    lengths = np.array([e["length"] for e in failures])
    summary: dict[str, Any] = {"episodes": len(episodes), "failures": len(failures)}
    if failures:
        hit = [e for e in failures if "hit_slot" in e]
        summary["crash_step_quartiles"] = [float(q) for q in np.percentile(lengths, [25, 50, 75])]
        summary["crash_by_step_10"] = int((lengths <= 10).sum())
        summary["hit_ahead_at_crash"] = sum(e["hit_ahead_at_crash"] for e in hit)
        summary["last_action_lane_change"] = sum(e["last_action_lane_change"] for e in hit)
        summary["hit_first_three_vehicles"] = sum(e["hit_slot"] <= 3 for e in hit)
        summary["hit_gap0_quartiles"] = [float(q) for q in np.percentile([e["hit_gap0"] for e in hit], [25, 50, 75])]
        summary["hit_in_ego_lane_at_start"] = sum(e["hit_lane_offset0"] == 0 for e in hit)
    for kind in PERTURBATIONS:
        for name, group in (("", episodes), ("failures_", failures),
                            ("late_failures_", [e for e in failures if e["length"] > 10])):  # fmt: skip
            flips = [f for e in group for f in e["flips"][kind]]
            if flips:
                k, n = sum(flips), len(flips)
                centre, half = (k + 1.92) / (n + 3.84), 1.96 * np.sqrt(k * (n - k) / n + 0.96) / (n + 3.84)
                summary[f"{name}flip_rate_{kind}"] = [k / n, max(0.0, centre - half), min(1.0, centre + half), n]
    outcome = np.array([e["failure"] for e in episodes])
    share = np.array([np.mean([f != e["failure"] for k in PERTURBATIONS for f in e["flips"][k]]) for e in episodes])
    auc = roc_auc(outcome, share)
    if auc is not None:
        n1 = int(outcome.sum())
        summary["perturbed_share_auc"] = [auc, auc_standard_error(auc, n1, len(outcome) - n1)]
    return summary


def cross_validated(data: Any, arch: str, feature_map: Any, folds: int = 5) -> dict[str, Any]:
    """Pooled out-of-fold AUC: each fold predicted by an AVF fitted, as advgym-evaluate fits one, on the others.

    Also the AUC among the noise-free episodes alone (the agent under test): how well the scene, not the
    noise level, ranks failures.
    """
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
    result: dict[str, Any] = {"folds": folds}
    noise_free = data.theta[:, 1] == 0
    for key, rows in (("", np.ones(len(data), dtype=bool)), ("noise0_", noise_free)):
        auc = roc_auc(data.failure[rows], predicted[rows])
        if auc is None:
            continue
        n1 = int(data.failure[rows].sum())
        result[f"{key}auc"], result[f"{key}auc_se"] = auc, auc_standard_error(auc, n1, int(rows.sum()) - n1)
        result[f"{key}episodes"], result[f"{key}failures"] = int(rows.sum()), n1
    return result


def auc_standard_error(auc: float, n_failures: int, n_successes: int) -> float:
    """Hanley & McNeil (1982), eq. 2: the standard error of an AUC from n₁ failures and n₀ successes."""
    q1, q2 = auc / (2 - auc), 2 * auc**2 / (1 + auc)
    var = (auc * (1 - auc) + (n_failures - 1) * (q1 - auc**2) + (n_successes - 1) * (q2 - auc**2)) / (
        n_failures * n_successes
    )
    return float(np.sqrt(max(var, 0.0)))


def input_maps(wrapper: Any) -> dict[str, Any]:
    """What the AVF is fitted on: x itself (None), the former driving-scene map, the lane map the domain declares."""
    from advgym.wrappers.features import DrivingSceneFeatures, LaneSceneFeatures

    names, lanes = wrapper.initial_condition_names, wrapper.avf_feature_map().lanes_count
    return {"x": None, "driving-scene": DrivingSceneFeatures(names, layout="scene", lanes_count=lanes),
            "driving-lanes": LaneSceneFeatures(names, layout="scene", lanes_count=lanes)}  # fmt: skip


def fit(case: str, archs: tuple[str, ...] = ("mlp", "dnd"),
        inputs: tuple[str, ...] = ("x", "driving-scene", "driving-lanes")) -> dict[str, Any]:  # fmt: skip
    """Held-out AUC and log-loss of the MLP and the DND on each input over the split seeds, and the 5-fold AUC."""
    import gymnasium as gym

    from advgym.avf.trainer import AVFTrainer, roc_auc
    from advgym.data.dataset import FailureDataset
    from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper

    data = FailureDataset.load(_data_dir(case) / "continuation")
    wrapper = get_initial_condition_wrapper(EnvSpec(env_id=ENV).make())
    assert isinstance(wrapper, gym.Wrapper)
    maps = input_maps(wrapper)
    noise = data.theta[:, 1]
    path = RESULTS / f"stock_avf_{case}.json"
    previous = json.loads(path.read_text()) if path.exists() else {}
    rows: list[dict[str, Any]] = [r for r in previous.get("rows", []) if previous.get("episodes") == len(data)
                                  and previous.get("data") == "continuation"]  # fmt: skip
    record = {"case": case, "policy": CASES[case], "env": ENV, "data": "continuation",
              "episodes": len(data), "failures": int(data.failure.sum()),
              "failures_at_noise_0": [int(data.failure[noise == 0].sum()), int((noise == 0).sum())],
              "declared_features": wrapper.avf_feature_map().record(), "rows": rows}  # fmt: skip
    auc = roc_auc(data.failure, noise)  # the noise level alone ranks (its failure rate rises with it)
    assert auc is not None
    n1 = int(data.failure.sum())
    record["noise_level_auc"] = [auc, auc_standard_error(auc, n1, len(data) - n1)]

    def save() -> None:  # after every row, so a stopped run keeps the rows it finished (and a rerun skips them)
        path.write_text(json.dumps(record, indent=2) + "\n")

    save()
    for arch in archs:
        for name in inputs:
            if any(r["arch"] == arch and r["inputs"] == name for r in rows):
                continue
            feature_map = maps[name]
            row: dict[str, Any] = {"arch": arch, "inputs": name}
            # the protocol advgym-evaluate uses: a random, failure-stratified 10 % held out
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
            row.update({"fits": fits, "auc_seed0": fits[0]["auc"], "auc_seed0_se": fits[0]["auc_se"],
                        "auc_mean": float(np.mean(aucs)), "auc_min": float(min(aucs)),
                        "auc_max": float(max(aucs))})  # fmt: skip
            print(f"{case} {arch} on {name}: held-out AUC {fits[0]['auc']:.3f} ± {fits[0]['auc_se']:.3f} "
                  f"(seed 0), mean {np.mean(aucs):.3f} [{min(aucs):.3f}, {max(aucs):.3f}]", flush=True)  # fmt: skip
            row["cross_validated"] = result = cross_validated(data, arch, feature_map)
            noise_free = (f", noise-free episodes {result['noise0_auc']:.3f} ± {result['noise0_auc_se']:.3f}"
                          if "noise0_auc" in result else "")  # fmt: skip
            print(f"{case} {arch} on {name}: 5-fold out-of-fold AUC {result['auc']:.3f} ± {result['auc_se']:.3f}"
                  f"{noise_free}", flush=True)  # fmt: skip
            rows.append(row)
            save()
    return record


def _auc(row: dict[str, Any] | None, key: str = "") -> str:
    if row is None or f"{key}auc" not in row:
        return "—"
    return f"{row[f'{key}auc']:.3f} ± {row[f'{key}auc_se']:.3f}"


def table() -> str:
    lines = ["| policy | data: failures / episodes (at noise 0) | AVF | on | held-out AUC, split seed 0 (± 1 s.e.) "
             "| mean [min, max] over split seeds 0-4 | 5-fold out-of-fold AUC | the same, noise-free episodes only |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for case in CASES:
        path = RESULTS / f"stock_avf_{case}.json"
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        f0, n0 = r["failures_at_noise_0"]
        for row in r["rows"]:
            cv = row.get("cross_validated")
            held = "—" if "auc_seed0" not in row else f"{row['auc_seed0']:.3f} ± {row['auc_seed0_se']:.3f}"
            spread = "—" if "auc_mean" not in row else (f"{row['auc_mean']:.3f} [{row['auc_min']:.3f}, "
                                                         f"{row['auc_max']:.3f}]")  # fmt: skip
            lines.append(
                f"| `{r['policy']}` | {r.get('data', 'continuation')}: {r['failures']} / {r['episodes']} "
                f"({f0} / {n0}) | {row['arch']} | {row['inputs']} | {held} | {spread} | {_auc(cv)} "
                f"| {_auc(cv, 'noise0_')} |"
            )
    baselines = [f"`{r['policy']}` {r['noise_level_auc'][0]:.3f} ± {r['noise_level_auc'][1]:.3f}" for r in
                 (json.loads((RESULTS / f"stock_avf_{c}.json").read_text()) for c in CASES
                  if (RESULTS / f"stock_avf_{c}.json").exists()) if "noise_level_auc" in r]  # fmt: skip
    if baselines:
        lines += ["", f"The noise level alone (θ, no scene) ranks the pooled episodes at AUC {'; '.join(baselines)}."]
    text = "\n".join(lines) + "\n"
    (RESULTS / "stock_avf.md").write_text(text)
    print(text)
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("speed", "data", "anatomy", "fit", "table"))
    parser.add_argument("--case", choices=tuple(CASES))
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per env for speed")
    parser.add_argument("--scenes", type=int, default=40, help="noise-free scenes replayed by anatomy")
    parser.add_argument("--archs", default="mlp,dnd", help="the AVF architectures to fit, comma-separated")
    parser.add_argument("--inputs", default="x,driving-scene,driving-lanes", help="what the AVF is fitted on")
    args = parser.parse_args()
    if args.what == "table":
        table()
    elif args.case is None:
        parser.error("--case is required for data and fit")
    elif args.what == "speed":
        speed(args.case, args.episodes)
    elif args.what == "anatomy":
        anatomy(args.case, args.scenes)
    elif args.what == "data":
        make_data(args.case, args.workers)
    else:
        fit(args.case, tuple(args.archs.split(",")), tuple(args.inputs.split(",")))


if __name__ == "__main__":
    main()
