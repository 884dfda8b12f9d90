"""advgym's Monte Carlo beside SB3's ``evaluate_policy`` and the simulator alone, in alternating rounds.

For each domain (the committed agents, the stock InvertedDoublePendulum-v5 PPO among them; Hopper-v5 a
PPO trained here for a few thousand steps) every
round runs, one after the other, with episodes drawn afresh from P_X for the round:

* ``sim``: the simulator alone, one fixed action for as many steps as advgym's episodes had, from
  advgym's x (not counting the P_X draws);
* ``evaluate_policy``: SB3's ``evaluate_policy(model, env, n, deterministic=True)`` on a plain env
  (its own reset draws x from P_X), and on a ``DummyVecEnv`` of 8 (``n`` a multiple of 8);
* ``advgym, predict``: ``RolloutEngine`` as it was before the direct forward pass: ``model.predict``
  per step, one episode at a time (``load_policy(path, direct=False)``, ``batch_size=1``), 1 worker;
* ``advgym``: ``RolloutEngine(path, env)`` as users get it, with 1 worker (in-process) and with 2
  worker processes (started before the first round; their start-up is reported apart). Each
  advgym run draws its n initial conditions from P_X inside the timed part, as ``VMCEstimator`` does.

The humanoid's observation normalisation is a ``VecNormalize`` for ``evaluate_policy`` (what a user
would wrap), advgym reads it from ``model.obs_norm.npz``. Rates are episodes per wall-clock second;
ratios are taken within a round (advgym's episodes/s over the contender's) and summarised as the
median and range over the rounds. advgym's outcomes with the direct path are checked, episode for
episode, against the ``predict`` path's. The machine may be shared: the load average is recorded.

    MUJOCO_GL=egl nice python benchmarks/bench_throughput.py --rounds 3
    MUJOCO_GL=egl nice python benchmarks/bench_throughput.py --domains idp --out benchmarks/results/throughput_idp.json
    python benchmarks/bench_throughput.py --domains idp --bits   # a batched forward's rows that differ from predict
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness.bench_models import fixed_action_loop
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

import advgym  # noqa: F401  (registers the advgym/* ids)
from advgym.engine.envs import get_initial_condition_wrapper, make_env
from advgym.engine.episode import episode_seeds
from advgym.engine.policies import ObservationNormalizer, find_obs_norm, load_policy
from advgym.engine.rollout import RolloutEngine

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
HOPPER_TRAIN_STEPS = 4096


@dataclass(frozen=True)
class Domain:
    name: str
    env_id: str
    """The id advgym evaluates (a stock id is mapped to its domain)."""
    plain_id: str
    """The env ``evaluate_policy`` runs: the same id (advgym's domains draw x from P_X at reset)."""
    policy: str | None
    """The committed agent, or None: a PPO trained here (Hopper)."""
    episodes: int


DOMAINS = {
    "cartpole": Domain(
        "CartPole", "advgym/CartPole-v0", "advgym/CartPole-v0", "examples/agents/cartpole/model.zip", 32
    ),
    "highway": Domain(
        "advgym highway", "advgym/Highway-v0", "advgym/Highway-v0", "examples/agents/highway/model.zip", 8
    ),
    "humanoid": Domain(
        "humanoid", "advgym/HumanoidStand-v0", "advgym/HumanoidStand-v0", "examples/agents/humanoid/model.zip", 8
    ),
    "highway-fast": Domain(
        "stock highway-fast-v0",
        "highway-fast-v0",
        "highway-fast-v0",
        "examples/agents/highway_fast_dqn_s0/model.zip",
        8,
    ),
    "hopper": Domain("stock Hopper-v5", "Hopper-v5", "Hopper-v5", None, 8),
    "idp": Domain(
        "stock InvertedDoublePendulum-v5",
        "InvertedDoublePendulum-v5",
        "InvertedDoublePendulum-v5",
        "examples/agents/idp_ppo_s0/model.zip",
        16,
    ),
}
CONTENDERS = ("sim", "evaluate_policy", "evaluate_policy_vec8", "advgym_predict", "advgym_w1", "advgym_w2")


def _policy_path(domain: Domain, directory: Path) -> Path:
    if domain.policy is not None:
        return REPO / domain.policy
    path = directory / "hopper_ppo.zip"
    if not path.exists():
        model = PPO("MlpPolicy", domain.plain_id, n_steps=512, batch_size=64, seed=0, device="cpu")
        model.learn(HOPPER_TRAIN_STEPS)
        model.save(path)
    return path


def _vec(domain: Domain, path: Path, n_envs: int) -> VecEnv:
    vec: VecEnv = DummyVecEnv([lambda: gym.make(domain.plain_id)] * n_envs)
    norm_path = find_obs_norm(path)
    if norm_path is not None:  # what a user evaluating a VecNormalize-trained agent wraps around the env
        norm = ObservationNormalizer.load(norm_path)
        vec = VecNormalize(vec, training=False, norm_reward=False, clip_obs=norm.clip_obs, epsilon=norm.epsilon)
        vec.obs_rms.mean, vec.obs_rms.var = norm.mean.copy(), norm.var.copy()
    return vec


def _timed(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, float]:
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def _outcomes(engine: RolloutEngine, wrapper: Any, n: int, r: int) -> list[Any]:
    """Plain Monte Carlo as advgym runs it: n draws from P_X (their cost counts), then the episodes."""
    xs = wrapper.sample_initial_conditions(n, np.random.default_rng([r, 1]))
    return list(engine.run(xs, episode_seeds(r, n)))


def bench_domain(domain: Domain, rounds: int, directory: Path) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)  # as in advgym's workers, for every contender
    path = _policy_path(domain, directory)
    model = load_policy(path, direct=False).model
    wrapper = get_initial_condition_wrapper(make_env(domain.env_id))
    sim_env = make_env(domain.env_id)
    plain, vec8 = _vec(domain, path, 1), _vec(domain, path, 8)
    n = domain.episodes
    rates: dict[str, list[float]] = {c: [] for c in CONTENDERS}
    steps: dict[str, list[float]] = {c: [] for c in CONTENDERS}
    same = True
    start = time.perf_counter()
    before = RolloutEngine(load_policy(path, direct=False), domain.env_id, workers=1, progress=False, batch_size=1)
    e1 = RolloutEngine(path, domain.env_id, workers=1, progress=False)
    e2 = RolloutEngine(path, domain.env_id, workers=2, progress=False)
    xs0 = wrapper.sample_initial_conditions(4, np.random.default_rng(99))
    list(e2.run(xs0, episode_seeds(99, 4)))  # start the pool
    startup = time.perf_counter() - start
    with before, e1, e2:
        for r in range(rounds):
            reference, t = _timed(_outcomes, before, wrapper, n, r)
            xs, seeds = np.array([o.initial_condition for o in reference]), episode_seeds(r, n)
            rates["advgym_predict"].append(n / t)
            steps["advgym_predict"].append(sum(o.length for o in reference) / n)
            lengths = [o.length for o in reference]
            for name, engine in (("advgym_w1", e1), ("advgym_w2", e2)):
                got, t = _timed(_outcomes, engine, wrapper, n, r)
                same = same and got == reference
                rates[name].append(n / t)
                steps[name].append(sum(o.length for o in got) / n)
            total, t = _timed(fixed_action_loop, sim_env, xs, seeds, lengths)
            rates["sim"].append(n / t)
            steps["sim"].append(total / n)
            for name, env, count in (("evaluate_policy", plain, n), ("evaluate_policy_vec8", vec8, 8 * -(-n // 8))):
                env.seed(1000 * r)
                (_, lens), t = _timed(
                    evaluate_policy, model, env, count, deterministic=True, return_episode_rewards=True, warn=False
                )
                rates[name].append(count / t)
                steps[name].append(float(np.mean(lens)))
            print(
                f"  {domain.name} round {r + 1}: " + ", ".join(f"{c} {rates[c][-1]:.3g}" for c in CONTENDERS),
                flush=True,
            )
    ratios = {}
    for ours in ("advgym_w1", "advgym_w2"):
        for other in ("evaluate_policy", "evaluate_policy_vec8", "advgym_predict", "sim"):
            values = np.array(rates[ours]) / np.array(rates[other])
            ratios[f"{ours}/{other}"] = [float(v) for v in values]
    return {"domain": domain.name, "env_id": domain.env_id, "policy": str(path.relative_to(REPO))
            if path.is_relative_to(REPO) else f"PPO MlpPolicy, {HOPPER_TRAIN_STEPS} steps, seed 0", "episodes": n,
            "rounds": rounds, "eps_per_s": rates, "mean_length": steps, "ratios": ratios,
            "outcomes_match_predict": same, "pool_start_s": startup}  # fmt: skip


def _median_range(values: list[float], digits: int = 2) -> str:
    return f"{np.median(values):.{digits}f} [{min(values):.{digits}f}, {max(values):.{digits}f}]"


def markdown(rows: list[dict[str, Any]], load: tuple[Any, Any]) -> str:
    lines = [
        f"Episodes/s, median [range] over {rows[0]['rounds']} alternating rounds; load average (1, 5, 15 min) "
        f"before {tuple(round(v, 1) for v in load[0])}, after {tuple(round(v, 1) for v in load[1])}.",
        "",
        "| domain | episodes/round | sim alone | evaluate_policy | evaluate_policy, VecEnv 8 "
        "| advgym, predict (before) | advgym, 1 worker | advgym, 2 workers |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [_median_range(r["eps_per_s"][c], 1 if np.median(r["eps_per_s"][c]) >= 1 else 3) for c in CONTENDERS]
        lines.append(f"| {r['domain']} | {r['episodes']} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "Ratios within a round (advgym's episodes/s over the other's), median [range]; mean episode length "
        "in steps (advgym's, evaluate_policy's); advgym's outcomes against the predict path's:",
        "",
        "| domain | 1 worker / evaluate_policy | 1 worker / VecEnv 8 | 2 workers / evaluate_policy "
        "| 1 worker / predict (before) | sim alone / 1 worker | length (advgym, evaluate_policy) | same outcomes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        q = r["ratios"]
        sim_over = [1 / v for v in q["advgym_w1/sim"]]
        length = f"{np.mean(r['mean_length']['advgym_w1']):.0f}, {np.mean(r['mean_length']['evaluate_policy']):.0f}"
        lines.append(
            f"| {r['domain']} | {_median_range(q['advgym_w1/evaluate_policy'])} | "
            f"{_median_range(q['advgym_w1/evaluate_policy_vec8'])} | {_median_range(q['advgym_w2/evaluate_policy'])} | "
            f"{_median_range(q['advgym_w1/advgym_predict'])} | {_median_range(sim_over)} | {length} | "
            f"{'yes' if r['outcomes_match_predict'] else 'NO'} |"
        )
    return "\n".join(lines) + "\n"


def batched_bits(domain: Domain, n: int = 1000) -> dict[str, Any]:
    """Rows of a batched forward pass whose Box action differs from ``predict``'s on that row alone.

    The observations are those of advgym's own episodes (8 from P_X, every step until n); the batched pass
    is the policy's own modules on all n rows at once (features, actor MLP, ``action_net``, clipped to the
    bounds as ``predict`` clips), the way a batched evaluation would compute them.
    """
    import torch

    torch.set_num_threads(1)
    path = REPO / str(domain.policy)
    model = load_policy(path, direct=False).model
    env = make_env(domain.env_id)
    wrapper = get_initial_condition_wrapper(env)
    observations: list[np.ndarray] = []
    starts = wrapper.sample_initial_conditions(8, np.random.default_rng(0))
    for x, seed in zip(starts, episode_seeds(0, 8), strict=True):
        obs, _ = env.reset(seed=int(seed), options={"initial_condition": x})
        done = False
        while not done and len(observations) < n:
            observations.append(obs)
            obs, _, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
            done = terminated or truncated
    batch = np.stack(observations)
    policy = model.policy
    with torch.inference_mode():
        features = policy.extract_features(torch.as_tensor(batch).float(), policy.pi_features_extractor)
        mean = policy.action_net(policy.mlp_extractor.forward_actor(features)).numpy()
    batched = np.clip(mean, policy.action_space.low, policy.action_space.high)
    one_by_one = np.stack([model.predict(o, deterministic=True)[0] for o in batch])
    differing = int((batched != one_by_one).any(axis=1).sum())
    record = {"domain": domain.name, "policy": domain.policy, "rows": len(batch), "rows_differing": differing,
              "largest_difference": float(np.abs(batched - one_by_one).max())}  # fmt: skip
    print(json.dumps(record))
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS / "throughput.json")
    parser.add_argument("--bits", action="store_true", help="only count a batched forward's rows that differ "
                        "from predict's (Box-action domains), into results/forward_bits.json")  # fmt: skip
    args = parser.parse_args()
    if args.bits:
        records = [batched_bits(DOMAINS[key]) for key in args.domains]
        (RESULTS / "forward_bits.json").write_text(json.dumps(records, indent=2) + "\n")
        return
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for key in args.domains:
            rows.append(bench_domain(DOMAINS[key], args.rounds, Path(tmp)))
            args.out.write_text(json.dumps({"load_before": load_before, "rows": rows}, indent=2))  # kept if stopped
    load = (load_before, os.getloadavg())
    args.out.write_text(json.dumps({"load_before": load[0], "load_after": load[1], "rows": rows}, indent=2))
    text = markdown(rows, load)
    args.out.with_suffix(".md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
