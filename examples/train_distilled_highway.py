"""Distil a privileged look-ahead shield into the highway agent with DAgger ("learning by cheating").

The expert sees what the agent cannot: it copies the highway-env simulator (which knows every
driver's hidden IDM/MOBIL parameters) and looks ``horizon`` policy steps ahead. At each state it
takes the student's greedy action a0; if some sequence of meta-actions after a0 stays
collision-free for ``horizon`` steps in all, the expert's action is a0 (no intervention), else it
is the escaping action the look-ahead rates best (collision-free for the horizon, then the longest
survival, then the largest safety margin; ``benchmarks/avoidability.py``'s ``search`` and
``safety_margin``). Each round plays the current student on scenes of a training mixture
(``hard_fraction``), a ``shield_fraction`` of the episodes driven by the shielded student (DAgger's
mixing), records (observation, expert action) at every step, and fits the student's policy network
(the value network is kept) by cross-entropy on the aggregate of all rounds' labels.

Writes a run directory that advgym reads like a training run's: ``model.zip`` (the final student,
a plain SB3 PPO file), ``checkpoints/`` (the starting agent and every round's student, θ progress
= their share of the labelled steps), ``dataset/`` (the FailureDataset of the students' own,
unshielded episodes: (x, θ, C), noise 0) and ``dagger/`` (each round's labels and ``rounds.json``,
the per-round log). Each round is saved when it ends; rerunning the same command resumes after
the last finished one.

    taskset -c 0 python examples/train_distilled_highway.py --run-dir runs/highway_distilled --seed 0
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from _common import parse_config, save_config
from advgym.wrappers.highway import SCENE_KINDS
from stable_baselines3 import PPO
from tqdm.auto import tqdm

import advgym  # noqa: F401  (registers the env ids)
from advgym.common.versions import versions
from advgym.data.callbacks import rescale_progress
from advgym.data.checkpoints import CheckpointEntry, index_path, read_index, write_index
from advgym.data.dataset import atomic_write_bytes, atomic_write_json, write_meta, write_shard
from advgym.data.theta import THETA_NAMES, theta_vector
from advgym.engine.envs import get_initial_condition_wrapper

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from avoidability import action_target, distinct_actions, safety_margin, search, step_copy

ENV_ID = "advgym/Highway-v0"


@dataclass
class Config:
    """Distil a look-ahead shield into a highway PPO agent by DAgger."""

    run_dir: str = field(default="runs/highway_distilled", metadata={"help": "output run directory"})
    start_from: str = field(
        default="examples/agents/highway/model.zip", metadata={"help": "the SB3 PPO agent the student starts as"}
    )
    rounds: int = field(default=4, metadata={"help": "DAgger rounds (roll out, label, fit)"})
    episodes: int = field(default=400, metadata={"help": "episodes rolled out and labelled per round"})
    final_episodes: int = field(
        default=400, metadata={"help": "unshielded episodes of the final student, recorded in the dataset"}
    )
    hard_fraction: float = field(default=0.5, metadata={"help": "share of hard scenes in the training mixture"})
    horizon: int = field(default=4, metadata={"help": "policy steps the shield looks ahead (a0 included)"})
    search_budget: int = field(default=300, metadata={"help": "simulated steps per look-ahead search"})
    margin_trigger: float = field(
        default=0.0, metadata={"help": "also intervene when a0 leaves a time to collision below this [s] (0: never)"}
    )
    shield_fraction: float = field(
        default=0.5, metadata={"help": "share of a round's episodes driven by the shielded student (DAgger β)"}
    )
    epochs: int = field(default=30, metadata={"help": "passes over the aggregate labels per fit"})
    batch_size: int = field(default=256, metadata={"help": "minibatch size of the fit"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam learning rate of the fit"})
    intervention_weight: float = field(
        default=10.0, metadata={"help": "loss weight of the labels where the shield intervened (others: 1)"}
    )
    intervention_share: float = field(
        default=0.0,
        metadata={"help": "share of each minibatch drawn with replacement from the interventions (0: none)"},
    )
    anchor: bool = field(
        default=True, metadata={"help": "where the shield did not intervene, fit the student's own action distribution"}
    )
    seed: int = field(default=0, metadata={"help": "seed of the scenes, episode seeds, shield choice and fit"})


# -- the expert ------------------------------------------------------------------------------------
def survives(highway: Any, steps: int, budget: list[int]) -> bool:
    """Whether some ``steps`` meta-actions from ``highway``'s state never collide (lazy depth-first search).

    Unlike ``avoidability.search`` it simulates a child only when its elder siblings' subtrees
    failed, so a state whose IDLE continuation is safe costs ``steps`` simulated steps, not
    ``5 * steps``. ``budget`` is a one-element list of the simulated steps left, shared by the
    calls; when it runs out the answer is False (the shield then intervenes: the cautious side).
    """
    if steps <= 0:
        return True
    index = highway.action_type.actions_indexes
    for name, _ in distinct_actions(highway):
        if budget[0] <= 0:
            return False
        budget[0] -= 1
        child = step_copy(highway, index[name])
        if not child._is_terminated() and survives(child, steps - 1, budget):
            return True
    return False


def expert_action(
    highway: Any, a0: int, horizon: int, remaining: int, budget: int, margin_trigger: float = 0.0
) -> tuple[int, bool]:
    """The shield's action at ``highway``'s state for the student's action ``a0``, and whether it intervened.

    ``remaining`` is the number of policy steps left in the episode (the look-ahead stops there).
    The shield intervenes when no continuation of a0 survives the horizon, or, with a positive
    ``margin_trigger`` [s], when a0 leaves a safety margin (least time to collision in the ego's
    lanes) below it and another action that survives the horizon leaves a larger one.
    """
    steps = min(horizon, remaining)
    child = step_copy(highway, a0)
    safe = not child._is_terminated() and survives(child, steps - 1, [budget])
    margin = safety_margin(child) if safe else -np.inf
    if safe and margin >= margin_trigger:
        return a0, False
    names, index = highway.action_type.actions, highway.action_type.actions_indexes
    best, best_score = a0, (True, steps - 1, margin) if safe else (False, -1, -np.inf)
    for name, _ in distinct_actions(highway, skip=[action_target(highway, names[a0])]):
        child = step_copy(highway, index[name])
        if child._is_terminated():
            continue
        result = search(child, steps - 1, budget)
        score = (result.verdict == "avoidable", result.deepest, safety_margin(child))
        if score > best_score:
            best, best_score = index[name], score
    return int(best), best != a0 or not safe


# -- rollouts ----------------------------------------------------------------------------------------
def greedy(model: PPO, obs: np.ndarray) -> int:
    return int(model.predict(obs, deterministic=True)[0])


def play(
    env: gym.Env, model: PPO, x: np.ndarray, seed: int, *, shielded: bool, label: bool, config: Config
) -> dict[str, Any]:
    """One episode of the student (``shielded``: the shielded student) from x; ``label``: with expert labels."""
    obs, _ = env.reset(seed=seed, options={"initial_condition": x})
    duration = int(env.unwrapped.config["duration"])
    observations, labels, interventions = [], [], []
    failure, episode_return, length, done = False, 0.0, 0, False
    while not done:
        a0 = greedy(model, obs)
        action = a0
        if label or shielded:
            expert, intervened = expert_action(
                env.unwrapped, a0, config.horizon, duration - length, config.search_budget, config.margin_trigger
            )
            observations.append(np.asarray(obs, dtype=np.float32))
            labels.append(expert)
            interventions.append(intervened)
            action = expert if shielded else a0
        obs, reward, terminated, truncated, info = env.step(action)
        episode_return += float(reward)
        length += 1
        failure = failure or bool(info["failure"])
        done = terminated or truncated
    return {"observations": observations, "labels": labels, "interventions": interventions,
            "failure": failure, "episode_return": episode_return, "length": length}  # fmt: skip


def roll_out(
    env: gym.Env, model: PPO, round_index: int, episodes: int, *, label: bool, config: Config
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, Any]]:
    """Play one round: (labels, the unshielded episodes' (x, C, ...), a summary per scene kind)."""
    wrapper = get_initial_condition_wrapper(env)
    rng = np.random.default_rng([config.seed, round_index])
    xs, kinds = wrapper.sample_scenes(episodes, rng)
    seeds = rng.integers(0, 2**31 - 1, size=episodes)
    shielded = rng.random(episodes) < (config.shield_fraction if label else 0.0)
    obs, labels, interventions, episode_rows = [], [], [], []
    bar = tqdm(range(episodes), desc=f"round {round_index}", unit="episode", mininterval=10)
    for i in bar:
        episode = play(env, model, xs[i], int(seeds[i]), shielded=bool(shielded[i]), label=label, config=config)
        obs += episode["observations"]
        labels += episode["labels"]
        interventions += episode["interventions"]
        outcome = {k: episode[k] for k in ("failure", "episode_return", "length")}
        episode_rows.append({"kind": kinds[i], "shielded": bool(shielded[i]), **outcome})
    label_arrays = {
        "observation": np.asarray(obs, dtype=np.float32).reshape(len(obs), *env.observation_space.shape),
        "label": np.asarray(labels, dtype=np.int64),
        "intervened": np.asarray(interventions, dtype=np.bool_),
    }
    own = [i for i in range(episodes) if not shielded[i]]
    episode_arrays = {
        "x": xs[own],
        "failure": np.array([episode_rows[i]["failure"] for i in own], dtype=np.bool_),
        "episode_return": np.array([episode_rows[i]["episode_return"] for i in own], dtype=np.float64),
        "length": np.array([episode_rows[i]["length"] for i in own], dtype=np.int64),
    }
    summary: dict[str, Any] = {}
    for kind in SCENE_KINDS:
        for mode in ("student", "shielded"):
            rows = [r for r in episode_rows if r["kind"] == kind and r["shielded"] == (mode == "shielded")]
            if rows:
                summary[f"{kind}/{mode}"] = {"episodes": len(rows), "failures": sum(r["failure"] for r in rows)}
    if label:
        summary["steps"] = len(labels)
        summary["interventions"] = int(label_arrays["intervened"].sum())
    return label_arrays, episode_arrays, summary


# -- the fit -------------------------------------------------------------------------------------------
def fit(model: PPO, labels: dict[str, np.ndarray], config: Config, round_index: int) -> dict[str, Any]:
    """Fit the policy network (not the value network) to the expert by weighted cross-entropy.

    Where the shield intervened the target is its action (weight ``intervention_weight``); elsewhere
    the expert's action is the acting student's own, and with ``anchor`` the target is that
    student's whole action distribution (``labels["student_probs"]``: the student distils itself
    there, so near-ties between actions of the same effect, e.g. LANE_LEFT and IDLE in the leftmost
    lane, stay as they were) instead of its argmax. With a positive ``intervention_share`` every
    minibatch holds that share of interventions drawn with replacement (the interventions are ~1 %
    of the labels: a minibatch of the shuffled labels holds two or three, too few to be fitted,
    even with a large weight). A random tenth of the labels is held out;
    returns how often the fitted argmax agrees with the acting student where the shield did not
    intervene, and with the shield where it did, on the held-out and the fitted labels.
    """
    rng = np.random.default_rng([config.seed, round_index, 1])
    torch.manual_seed(int(rng.integers(2**31)))
    n = len(labels["label"])
    held = np.zeros(n, dtype=bool)
    held[rng.choice(n, size=n // 10, replace=False)] = True
    obs = torch.as_tensor(labels["observation"])
    actions = torch.as_tensor(labels["label"])
    intervened = torch.as_tensor(labels["intervened"])
    targets = torch.nn.functional.one_hot(actions, int(model.action_space.n)).float()
    if config.anchor:
        targets = torch.where(intervened[:, None], targets, torch.as_tensor(labels["student_probs"]))
    weights = torch.where(intervened, config.intervention_weight, 1.0)
    policy = model.policy
    params = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    optimizer = torch.optim.Adam(params, lr=config.learning_rate)
    train = np.flatnonzero(~held)
    shield_train, other_train = train[labels["intervened"][train]], train[~labels["intervened"][train]]
    drawn = round(config.intervention_share * config.batch_size) if len(shield_train) else 0
    for _ in range(config.epochs):
        if drawn:  # each minibatch: batch_size - drawn other labels, in turn, and drawn interventions
            rng.shuffle(other_train)
            step = config.batch_size - drawn
            batches = [np.concatenate([other_train[start : start + step], rng.choice(shield_train, drawn)])
                       for start in range(0, len(other_train), step)]  # fmt: skip
        else:
            rng.shuffle(train)
            batches = [train[start : start + config.batch_size] for start in range(0, len(train), config.batch_size)]
        for indices in batches:
            batch = torch.as_tensor(indices)
            log_probs = torch.log_softmax(policy.get_distribution(obs[batch]).distribution.logits, dim=1)
            loss = -(weights[batch] * (targets[batch] * log_probs).sum(1)).sum() / weights[batch].sum()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        predicted = policy.get_distribution(obs).distribution.probs.argmax(1).numpy()
    agrees = predicted == labels["label"]
    shield = labels["intervened"]
    stats: dict[str, Any] = {"held_out": int(held.sum()), "held_out_interventions": int((held & shield).sum())}
    for part, mask in (("held_out", held), ("fitted", ~held)):
        stats[f"{part}/agreement_student"] = float(agrees[mask & ~shield].mean())
        stats[f"{part}/agreement_shield"] = float(agrees[mask & shield].mean()) if (mask & shield).any() else None
    return stats


def student_probs(model: PPO, observations: np.ndarray) -> np.ndarray:
    """The student's action probabilities at ``observations`` (float32, shape ``(n, actions)``)."""
    with torch.no_grad():
        return model.policy.get_distribution(torch.as_tensor(observations)).distribution.probs.numpy()


# -- the run ------------------------------------------------------------------------------------------
def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(path, lambda f: np.savez(f, **arrays))


def _load_labels(paths: list[Path]) -> dict[str, np.ndarray]:
    parts = [dict(np.load(p, allow_pickle=False)) for p in paths]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def main(config: Config) -> Path:
    torch.set_num_threads(1)
    run_dir = Path(config.run_dir)
    save_config(config, run_dir)
    dagger, checkpoints, dataset = run_dir / "dagger", run_dir / "checkpoints", run_dir / "dataset"
    for directory in (dagger, checkpoints, dataset):
        directory.mkdir(parents=True, exist_ok=True)
    env = gym.make(ENV_ID, hard_fraction=config.hard_fraction)
    wrapper = get_initial_condition_wrapper(env)
    meta = {"env_id": ENV_ID, "env_config": wrapper.config(),
            "initial_condition_names": list(wrapper.initial_condition_names), "theta_names": list(THETA_NAMES),
            "versions": versions(), "algorithm": "PPO", "n_envs": 1, "total_timesteps": 0}  # fmt: skip
    log_path = dagger / "rounds.json"
    log: list[dict[str, Any]] = json.loads(log_path.read_text()) if log_path.is_file() else []
    if not index_path(checkpoints).is_file():  # student 0: the starting agent, progress 0
        shutil.copy2(config.start_from, checkpoints / "ckpt-000000000.zip")
        write_index(checkpoints, [CheckpointEntry("ckpt-000000000.zip", timesteps=0, progress=0.0)])
    entries = read_index(checkpoints)
    steps = entries[-1].timesteps

    def record_episodes(round_index: int, student: CheckpointEntry, episodes: dict[str, np.ndarray]) -> None:
        n = len(episodes["x"])
        theta = np.tile(theta_vector(round_index / config.rounds, 0.0), (n, 1))
        write_shard(dataset / f"shard-{round_index:06d}.npz", {**episodes, "theta": theta,
                    "timestep": np.full(n, student.timesteps), "env_index": np.zeros(n, dtype=np.int64),
                    "source": np.zeros(n, dtype=np.int8)})  # fmt: skip
        write_meta(dataset, {**meta, "total_timesteps": max(steps, 1)})

    for round_index in range(len(entries) - 1, config.rounds):
        start = time.perf_counter()
        student_entry = entries[round_index]
        model = PPO.load(student_entry.path, device="cpu")
        labels_path, summary_path = dagger / f"labels-{round_index:02d}.npz", dagger / f"rollout-{round_index:02d}.json"
        if labels_path.is_file() and summary_path.is_file():  # rolled out before a crash: fit only
            summary = json.loads(summary_path.read_text())
        else:
            label_arrays, episode_arrays, summary = roll_out(
                env, model, round_index, config.episodes, label=True, config=config
            )
            label_arrays["student_probs"] = student_probs(model, label_arrays["observation"])
            record_episodes(round_index, student_entry, episode_arrays)
            _save_npz(labels_path, label_arrays)
            atomic_write_json(summary_path, summary)
        rolled = time.perf_counter() - start
        aggregate = _load_labels([dagger / f"labels-{r:02d}.npz" for r in range(round_index + 1)])
        fit_stats = fit(model, aggregate, config, round_index)
        steps += summary["steps"]
        name = f"ckpt-{steps:09d}.zip"
        model.save(checkpoints / name)
        write_index(checkpoints, [*entries, CheckpointEntry(name, steps, progress=(round_index + 1) / config.rounds)])
        entries = read_index(checkpoints)
        log.append({"round": round_index, "student": student_entry.name, "fitted": name, **summary,
                    "aggregate_labels": len(aggregate["label"]), "fit": fit_stats,
                    "rollout_seconds": rolled, "seconds": time.perf_counter() - start})  # fmt: skip
        atomic_write_json(log_path, log)
        print(json.dumps(log[-1]), flush=True)

    final = entries[config.rounds]
    if not (run_dir / "model.zip").is_file():
        start = time.perf_counter()
        model = PPO.load(final.path, device="cpu")
        _, episode_arrays, summary = roll_out(
            env, model, config.rounds, config.final_episodes, label=False, config=config
        )
        record_episodes(config.rounds, final, episode_arrays)
        rescale_progress(run_dir, max(steps, 1))  # θ progress = the share of the labelled steps a student was fit on
        model.save(run_dir / "model.zip")
        log.append({"round": config.rounds, "student": final.name, **summary, "seconds": time.perf_counter() - start})
        atomic_write_json(log_path, log)
        print(json.dumps(log[-1]), flush=True)
    env.close()
    print(f"done: {config.rounds} rounds, {steps} labelled steps, final student {run_dir / 'model.zip'}")
    return run_dir


if __name__ == "__main__":
    main(parse_config(Config))
