"""Whether some action sequence avoids the collision in each kind of ``advgym/Highway-v0`` scene.

A failure no policy can avoid measures the scene, not the agent. For each P_X component of the
highway domain (``benign`` and the hard ``cut_in``, ``boxed_in``, ``tailgater``), this draws
scenes x from the domain's own generators (``HighwayScenario.sample_components``, default
configuration), runs the committed agent on each, and searches the tree of meta-action sequences
(5 actions at each of the 20 policy steps) for one that reaches the end of the episode without a
collision. A scene is

* **avoidable** when the search found such a sequence; it is then replayed from ``reset`` through
  the wrapper, with the episode's seed, and must give a collision-free episode (exact);
* **unavoidable** when the search exhausted the tree: every sequence collides (exact, see below);
* **undecided** when the node budget (``--budget``, simulated policy steps) ran out first.

The search is a depth-first search with state cloning (``copy.deepcopy`` of the highway-env env;
the simulation is deterministic once the scene is built). It is exhaustive up to two exact
reductions: a branch is cut at its first collision (C is "collided at any step"), and of the
actions that give the ego the same target lane and target speed only the first is simulated (the
meta-action only sets those two targets, so the next state is the same). Children are tried in
the order IDLE, SLOWER, LANE_LEFT, LANE_RIGHT, FASTER, after a stable sort by a safety margin
(the least time to collision with a car in the ego's current or target lane, capped at 8 s), which
only changes how soon an avoiding sequence is found, never the verdict. A proof of
unavoidability costs about 3.5× more nodes per second of episode that some sequence survives:
on hand-made scenes with a wall of 12 m/s cars across the road (the ego cannot go below 20 m/s),
180 nodes when every sequence collides within 4 s, 2,520 within 7 s, and more than 20,000 (the
default budget) when some survive 9 s.

For each failure of the agent the search also finds its *point of no return*: the last step t
after which the agent's own first t actions still leave a collision-free continuation (found by
bisection: avoidability of a prefix is monotone in its length), so the agent's action t + 1 made
the collision certain, ``crash step - t`` steps before it happened; and which of the other
meta-actions would have escaped there.

"Avoidable" means by an open-loop sequence chosen knowing x, including the other drivers' IDM/MOBIL
parameters, which the agent does not observe: it bounds what any policy can do from above.

Results go to ``benchmarks/results/avoidability_highway.{json,md}``, rewritten every few scenes;
a run that stops resumes where it stopped (same ``--seed`` and ``--budget``), and a larger
``--scenes`` extends the same scene sequence.

    nice -n 10 taskset -c 0 python benchmarks/avoidability.py --scenes 200
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from advgym.wrappers.highway import SCENE_KINDS
from tqdm.auto import tqdm

import advgym  # noqa: F401  (registers the env ids)
from advgym.data.dataset import atomic_write_json
from advgym.engine.envs import get_initial_condition_wrapper
from advgym.engine.episode import episode_seeds
from advgym.engine.policies import Policy
from advgym.engine.rollout import RolloutEngine

REPO = Path(__file__).resolve().parent.parent
ENV_ID = "advgym/Highway-v0"
AGENT = "examples/agents/highway/model.zip"
OUT = REPO / "benchmarks" / "results" / "avoidability_highway"
ORDER = ("IDLE", "SLOWER", "LANE_LEFT", "LANE_RIGHT", "FASTER")
"""The order in which the search tries the meta-actions (before the safety-margin sort)."""
MARGIN_CAP = 8.0
"""Times to collision above this [s] count as equally safe, so the search keeps ``ORDER`` among them."""
DRAW_CHUNK = 10_000
"""Scenes are drawn from P_X in chunks of this size from ``np.random.default_rng(seed)``."""
SAVE_EVERY = 20.0
"""Seconds between rewrites of the partial results."""


@dataclass(frozen=True)
class SearchResult:
    """What the search over action sequences found from one state."""

    verdict: str
    """``"avoidable"``, ``"unavoidable"`` or ``"undecided"`` (node budget exhausted)."""
    actions: tuple[int, ...] | None
    """A collision-free sequence of action indices to the end of the episode, when avoidable."""
    nodes: int
    """Policy steps simulated."""
    seconds: float
    """Wall-clock time of the search."""
    deepest: int
    """Most steps any collision-free prefix reached (for unavoidable scenes: the latest possible collision - 1)."""


# -- the search -----------------------------------------------------------------------------------
def action_target(highway: Any, name: str) -> tuple[int, float]:
    """The ego's (target lane, target speed) after meta-action ``name``, as ``MDPVehicle.act`` sets them."""
    ego = highway.vehicle
    lane, speed = ego.target_lane_index, float(ego.target_speed)
    if name in ("FASTER", "SLOWER"):
        index = ego.speed_to_index(ego.speed) + (1 if name == "FASTER" else -1)
        speed = float(ego.target_speeds[int(np.clip(index, 0, ego.target_speeds.size - 1))])
    elif name in ("LANE_LEFT", "LANE_RIGHT"):
        start, end, i = lane
        count = len(highway.road.network.graph[start][end])
        candidate = (start, end, int(np.clip(i + (1 if name == "LANE_RIGHT" else -1), 0, count - 1)))
        if highway.road.network.get_lane(candidate).is_reachable_from(ego.position):
            lane = candidate
    return int(lane[2]), speed


def distinct_actions(highway: Any, skip: Sequence[tuple[int, float]] = ()) -> Iterator[tuple[str, tuple[int, float]]]:
    """The meta-actions in ``ORDER`` that give the ego distinct targets, as (name, (target lane, target speed)).

    A meta-action only sets those two targets, so actions with the same ones lead to the same next
    state: only the first of them is yielded, and none whose targets are in ``skip``. Lazy, so a
    search that stops at the first good child computes no further targets.
    """
    tried = set(skip)
    for name in ORDER:
        target = action_target(highway, name)
        if target not in tried:
            tried.add(target)
            yield name, target


def step_copy(highway: Any, action: int) -> Any:
    """A copy of the highway-env env one policy step later (the dynamics of ``AbstractEnv.step``)."""
    child = copy.deepcopy(highway)
    child.time += 1 / child.config["policy_frequency"]
    child._simulate(action)
    return child


def safety_margin(highway: Any) -> float:
    """Least time to collision [s] with a car in the ego's current or target lane, capped at ``MARGIN_CAP``."""
    ego = highway.vehicle
    lanes = {ego.lane_index[2], ego.target_lane_index[2]}
    margin = MARGIN_CAP
    for car in highway.road.vehicles:
        if car is ego or (car.lane_index[2] not in lanes and car.target_lane_index[2] not in lanes):
            continue
        ahead = car.position[0] >= ego.position[0]
        closing = ego.speed - car.speed if ahead else car.speed - ego.speed
        if closing > 0:
            gap = max(abs(car.position[0] - ego.position[0]) - ego.LENGTH, 0.0)
            margin = min(margin, gap / closing)
    return margin


def search(highway: Any, steps: int, budget: int) -> SearchResult:
    """Depth-first search for ``steps`` meta-actions from ``highway``'s state that never collide.

    ``highway`` is the unwrapped highway-env env (left unchanged); ``budget`` caps the policy steps
    simulated. See the module docstring for why "unavoidable" is exact.
    """
    start, nodes, deepest = time.perf_counter(), 0, 0
    names = highway.action_type.actions
    index = {name: a for a, name in names.items()}
    stack: list[tuple[Any, tuple[int, ...]]] = [(highway, ())]
    if steps <= 0:
        return SearchResult("avoidable", (), 0, 0.0, 0)
    while stack:
        node, prefix = stack.pop()
        children = []
        for rank, (name, target) in enumerate(distinct_actions(node)):
            if nodes >= budget:
                return SearchResult("undecided", None, nodes, time.perf_counter() - start, deepest)
            child = step_copy(node, index[name])
            nodes += 1
            assert (int(child.vehicle.target_lane_index[2]), float(child.vehicle.target_speed)) == target
            if child._is_terminated():
                continue
            actions = (*prefix, index[name])
            deepest = max(deepest, len(actions))
            if len(actions) == steps:
                return SearchResult("avoidable", actions, nodes, time.perf_counter() - start, deepest)
            children.append((-safety_margin(child), rank, child, actions))
        children.sort(key=lambda c: (c[0], c[1]))
        stack.extend((child, actions) for _, _, child, actions in reversed(children))
    return SearchResult("unavoidable", None, nodes, time.perf_counter() - start, deepest)


def replay(env: gym.Env, x: np.ndarray, seed: int, actions: Sequence[int]) -> tuple[Any, bool, int]:
    """Reset ``env`` to (x, seed) and take ``actions``; return the highway-env env, C so far and steps taken.

    The highway-env env returned is ``env.unwrapped`` itself: the next reset of ``env`` changes it.
    """
    env.reset(seed=seed, options={"initial_condition": x})
    steps = 0
    for action in actions:
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
        if info["failure"]:
            return env.unwrapped, True, steps
        if terminated or truncated:
            break
    return env.unwrapped, False, steps


def search_scene(env: gym.Env, x: np.ndarray, seed: int, budget: int, prefix: Sequence[int] = ()) -> SearchResult:
    """:func:`search` from the state after ``prefix``; an avoiding sequence is confirmed by a replay from reset.

    A ``prefix`` that collides has no collision-free continuation: "unavoidable", with no search.
    """
    highway, failed, _ = replay(env, x, seed, prefix)
    if failed:
        return SearchResult("unavoidable", None, 0, 0.0, 0)
    result = search(highway, int(highway.config["duration"]) - len(prefix), budget)
    if result.actions is not None:
        _, failed, steps = replay(env, x, seed, (*prefix, *result.actions))
        if failed or steps != highway.config["duration"]:
            raise RuntimeError(f"the avoiding sequence found for x (seed {seed}) collides on replay: {result}")
    return result


def point_of_no_return(env: gym.Env, x: np.ndarray, seed: int, actions: Sequence[int], budget: int) -> dict:
    """Where an avoidable scene became a collision for the agent, and which other actions would have escaped.

    ``actions`` are the agent's actions up to and including the one in whose step it collided.
    Returns the last t such that the agent's first t actions leave a collision-free continuation
    (by bisection), the agent's action t + 1 (the fatal one, named by its effect: the first action
    in ``ORDER`` that sets the same targets), the other meta-actions (distinct in their targets)
    from which a collision-free continuation exists at that state, and the search cost.
    ``no_return_exact`` is False when a search ran out of budget (t is then a lower bound).
    """
    lo, hi, nodes, seconds, exact = 0, len(actions), 0, 0.0, True  # avoidable after lo actions; not after hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        result = search_scene(env, x, seed, budget, actions[:mid])
        nodes, seconds, exact = nodes + result.nodes, seconds + result.seconds, exact and result.verdict != "undecided"
        lo, hi = (mid, hi) if result.verdict == "avoidable" else (lo, mid)
    highway, _, _ = replay(env, x, seed, actions[:lo])
    names, index = highway.action_type.actions, highway.action_type.actions_indexes
    targets = {name: action_target(highway, name) for name in ORDER}  # now: the searches below reset the env
    chosen = action_target(highway, names[int(actions[lo])])
    fatal = next(name for name in ORDER if targets[name] == chosen)  # by effect: LANE_LEFT in lane 0 is IDLE
    alternatives = [name for name, _ in distinct_actions(highway, skip=[chosen])]  # before the searches reset it
    escapes = []
    for name in alternatives:
        result = search_scene(env, x, seed, budget, [*actions[:lo], index[name]])
        nodes, seconds, exact = nodes + result.nodes, seconds + result.seconds, exact and result.verdict != "undecided"
        if result.verdict == "avoidable":
            escapes.append(name)
    assert escapes or not exact, "a state with a collision-free continuation has an action that starts one"
    return {"no_return_step": lo, "fatal_action": fatal, "alternatives": len(alternatives), "escapes": escapes,
            "no_return_exact": exact, "no_return_nodes": nodes, "no_return_seconds": seconds}  # fmt: skip


# -- scenes and the agent ---------------------------------------------------------------------------
def draw_scenes(wrapper: Any, kinds: Sequence[str], n: int, seed: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The first ``n`` scenes of each kind in the P_X stream ``np.random.default_rng(seed)``: (indices, x).

    The stream is drawn in chunks of ``DRAW_CHUNK`` scenes, so a larger ``n`` extends the same
    sequence. A scene's index is its position in the stream; its episode seed is
    ``episode_seeds(seed, ...)[index]``.
    """
    rng = np.random.default_rng(seed)
    found: dict[str, list[tuple[int, np.ndarray]]] = {kind: [] for kind in kinds}
    offset = 0
    while any(len(rows) < n for rows in found.values()):
        xs, labels = wrapper.sample_components(DRAW_CHUNK, rng)
        for kind, rows in found.items():
            rows.extend((offset + int(i), xs[i]) for i in np.flatnonzero(labels == kind)[: n - len(rows)])
        offset += DRAW_CHUNK
    return {
        kind: (np.array([i for i, _ in rows], dtype=np.int64), np.array([x for _, x in rows]))
        for kind, rows in found.items()
    }


def agent_actions(policy: Policy, env: gym.Env, x: np.ndarray, seed: int) -> tuple[list[int], bool]:
    """The agent's actions in the episode (x, seed) and whether it failed (as ``run_episode`` runs it)."""
    obs, _ = env.reset(seed=seed, options={"initial_condition": x})
    policy.reset(seed)
    actions, done, failure = [], False, False
    while not done:
        actions.append(int(policy(obs)))
        obs, _, terminated, truncated, info = env.step(actions[-1])
        failure, done = failure or info["failure"], terminated or truncated
    return actions, failure


def evaluate_scenes(
    engine: RolloutEngine, env: gym.Env, indices: np.ndarray, xs: np.ndarray, seeds: np.ndarray, budget: int
) -> Iterator[dict[str, Any]]:
    """One record per scene: the agent's outcome, the verdict and, for the agent's failures, the point of no return."""
    idle = env.unwrapped.action_type.actions_indexes["IDLE"]
    duration = int(env.unwrapped.config["duration"])
    for index, x, seed, outcome in zip(indices, xs, seeds, engine.run(xs, seeds), strict=True):
        result = search_scene(env, x, int(seed), budget)
        _, idle_failed, _ = replay(env, x, int(seed), [idle] * duration)
        record: dict[str, Any] = {
            "index": int(index), "seed": int(seed), "agent_failure": bool(outcome.failure),
            "agent_length": int(outcome.length), "idle_safe": not idle_failed,
            **{k: v for k, v in asdict(result).items() if k != "actions"},
            "actions": None if result.actions is None else _spell(env, result.actions),
        }  # fmt: skip
        if result.verdict != "avoidable":
            record["initial_condition"] = [float(v) for v in x]
        if outcome.failure:
            actions, failed = agent_actions(engine.policy, env, x, int(seed))
            assert failed and len(actions) == outcome.length, "the agent's replay must repeat its episode"
            record["agent_actions"] = _spell(env, actions)
            if result.verdict == "avoidable":
                record.update(point_of_no_return(env, x, int(seed), actions, budget))
        yield record


def _spell(env: gym.Env, actions: Sequence[int]) -> str:
    """Actions as letters: I(DLE), S(LOWER), L(ANE_LEFT), R(ANE_RIGHT), F(ASTER)."""
    letters = {"IDLE": "I", "SLOWER": "S", "LANE_LEFT": "L", "LANE_RIGHT": "R", "FASTER": "F"}
    return "".join(letters[env.unwrapped.action_type.actions[int(a)]] for a in actions)


# -- the table ------------------------------------------------------------------------------------
def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-kind counts and rates (JSON-able)."""
    n = len(records)
    verdicts = [r["verdict"] for r in records]
    failures = [r for r in records if r["agent_failure"]]
    nodes = np.array([r["nodes"] for r in records])
    seconds = np.array([r["seconds"] for r in records])
    no_return = [r for r in failures if "no_return_step" in r]
    return {
        "scenes": n,
        "agent_failures": len(failures),
        "agent_failure_rate": len(failures) / n,
        **{v: verdicts.count(v) for v in ("avoidable", "unavoidable", "undecided")},
        "avoidable_fraction": verdicts.count("avoidable") / n,
        "idle_safe_fraction": float(np.mean([r["idle_safe"] for r in records])),
        "agent_failures_avoidable": sum(r["verdict"] == "avoidable" for r in failures),
        "agent_failures_avoidable_fraction": (
            sum(r["verdict"] == "avoidable" for r in failures) / len(failures) if failures else None
        ),
        "seconds_before_crash_of_fatal_action": [r["agent_length"] - r["no_return_step"] for r in no_return],
        "fatal_actions": {a: sum(r["fatal_action"] == a for r in no_return) for a in ORDER},
        "escape_counts": [len(r["escapes"]) for r in no_return],
        "escape_actions": {a: sum(a in r["escapes"] for r in no_return) for a in ORDER},
        "nodes_mean": float(nodes.mean()), "nodes_median": float(np.median(nodes)), "nodes_max": int(nodes.max()),
        "seconds_mean": float(seconds.mean()), "seconds_max": float(seconds.max()),
        "seconds_per_node": float(seconds.sum() / max(nodes.sum(), 1)),
    }  # fmt: skip


def markdown(results: dict[str, Any]) -> str:
    meta = results["meta"]
    lines = ["## highway — can some action sequence avoid the collision?", "",
             f"`{meta['env_id']}` (default configuration), agent `{meta['agent']}`, scenes drawn from each "
             f"generator of P_X (seed {meta['seed']}), node budget {meta['budget']} policy steps per scene.", "",
             "| kind | scenes | agent fails | avoidable | unavoidable | undecided | IDLE throughout is safe "
             "| agent's failures avoidable | search nodes per scene: mean, median, max | search s per scene: mean, max "
             "| ms per node |", "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for kind, s in results["summary"].items():
        share = s["agent_failures_avoidable_fraction"]
        share_cell = "—" if share is None else f"{s['agent_failures_avoidable']}/{s['agent_failures']} ({share:.0%})"
        lines.append(
            f"| {kind} | {s['scenes']} | {s['agent_failures']} ({s['agent_failure_rate']:.1%}) "
            f"| {s['avoidable']} ({s['avoidable_fraction']:.1%}) | {s['unavoidable']} | {s['undecided']} "
            f"| {s['idle_safe_fraction']:.0%} | {share_cell} "
            f"| {s['nodes_mean']:.0f}, {s['nodes_median']:.0f}, {s['nodes_max']} "
            f"| {s['seconds_mean']:.2f}, {s['seconds_max']:.1f} | {1000 * s['seconds_per_node']:.1f} |"
        )
    lines += ["", "The agent's failures, at their point of no return (after the agent's earlier actions a "
              "collision-free continuation still existed, after this action none): the fatal action (by its "
              "effect: LANE_LEFT in the leftmost lane counts as IDLE), the steps "
              "from it to the collision (1: in the same step), how many of the other meta-actions (those that "
              "set other targets) would still have escaped, and which.", "",
              "| kind | failures | fatal action: " + ", ".join(ORDER) + " | steps to the collision: 1, 2, 3, 4, ≥ 5 "
              "| escaping alternatives: 0, 1, 2, ≥ 3 | escaping action: " + ", ".join(ORDER) + " |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for kind, s in results["summary"].items():
        if not s["agent_failures"]:
            continue
        lead = np.array(s["seconds_before_crash_of_fatal_action"], dtype=int)
        leads = [int((lead == k).sum()) for k in (1, 2, 3, 4)] + [int((lead >= 5).sum())]
        escapes = np.array(s["escape_counts"], dtype=int)
        escape_hist = [int((escapes == k).sum()) for k in (0, 1, 2)] + [int((escapes >= 3).sum())]
        fatal = ", ".join(str(s["fatal_actions"][a]) for a in ORDER)
        escaping = ", ".join(str(s["escape_actions"][a]) for a in ORDER)
        lines.append(
            f"| {kind} | {s['agent_failures']} | {fatal} | {', '.join(map(str, leads))} "
            f"| {', '.join(map(str, escape_hist))} | {escaping} |"
        )
    lines += ["", "Avoidable: a collision-free sequence of the 5 meta-actions over the 20 policy steps was found "
              "and replayed from reset (exact). Unavoidable: the depth-first search exhausted the tree, "
              "cutting branches at their first collision and merging actions that set the same target lane "
              "and speed (exact). Undecided: the node budget ran out. A sequence is chosen knowing x (the "
              "other drivers' parameters too): avoidable bounds what any policy can do from above. "
              "See `benchmarks/avoidability.py`."]  # fmt: skip
    return "\n".join(lines) + "\n"


def _load(path: Path, meta: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """The records of an earlier run with the same settings, to resume it."""
    if not path.is_file():
        return {}
    saved = json.loads(path.read_text())
    mismatch = [
        f"{k}: {saved['meta'].get(k)!r} there, {v!r} here" for k, v in meta.items() if saved["meta"].get(k) != v
    ]
    if mismatch:
        raise ValueError(
            f"{path} holds a run with other settings ({'; '.join(mismatch)}); "
            "rerun with its settings to resume it, or pass another --out"
        )
    return dict(saved["scenes"])


def run(
    kinds: Sequence[str], scenes: int, seed: int, budget: int, out: Path = OUT, agent: str = AGENT
) -> dict[str, Any]:
    """Evaluate the first ``scenes`` scenes of each kind (resuming ``out``.json) and write the json and md."""
    torch.set_num_threads(1)  # as RolloutEngine runs the agent, so that the agent's replays repeat its episodes
    env = gym.make(ENV_ID)
    wrapper = get_initial_condition_wrapper(env)
    meta = {"env_id": ENV_ID, "env_config": wrapper.config(), "agent": agent, "seed": seed, "budget": budget,
            "order": list(ORDER), "margin_cap_s": MARGIN_CAP, "draw_chunk": DRAW_CHUNK}  # fmt: skip
    json_path, md_path = out.with_suffix(".json"), out.with_suffix(".md")
    records = _load(json_path, meta)
    drawn = draw_scenes(wrapper, kinds, scenes, seed)

    def save() -> dict[str, Any]:
        ordered = {k: records[k] for k in SCENE_KINDS if records.get(k)}
        results = {"meta": meta, "summary": {k: summarise(v) for k, v in ordered.items()}, "scenes": ordered}
        atomic_write_json(json_path, results)
        md_path.write_text(markdown(results))
        return results

    with RolloutEngine(str(REPO / agent), ENV_ID, workers=1, progress=False) as engine:
        for kind in kinds:
            done = records.setdefault(kind, [])
            indices, xs = drawn[kind]
            if [r["index"] for r in done] != indices[: len(done)].tolist():
                raise ValueError(f"{json_path}: the stored {kind} scenes are not this run's scene sequence")
            todo = slice(len(done), scenes)
            seeds = episode_seeds(seed, int(indices.max()) + 1)[indices]
            bar = tqdm(total=scenes, initial=min(len(done), scenes), desc=kind, unit="scene")
            last_save = time.monotonic()
            for record in evaluate_scenes(engine, env, indices[todo], xs[todo], seeds[todo], budget):
                done.append(record)
                bar.update(1)
                failures = sum(r["agent_failure"] for r in done)
                bar.set_postfix(agent_failures=failures, not_avoidable=sum(r["verdict"] != "avoidable" for r in done))
                if time.monotonic() - last_save > SAVE_EVERY:
                    save()
                    last_save = time.monotonic()
            bar.close()
            save()
    env.close()
    return save()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--kinds", nargs="+", choices=SCENE_KINDS, default=list(SCENE_KINDS),
                        help="P_X components to evaluate (default: all four)")  # fmt: skip
    parser.add_argument("--scenes", type=int, default=200, help="scenes per kind (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the P_X stream and the episode seeds")
    parser.add_argument("--budget", type=int, default=20_000,
                        help="policy steps the search may simulate per scene before it says undecided")  # fmt: skip
    parser.add_argument("--out", type=Path, default=OUT, help="results path without suffix (.json and .md)")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.budget < 1:
        parser.error(f"--scenes and --budget must be positive, got {args.scenes} and {args.budget}")
    try:
        results = run(args.kinds, args.scenes, args.seed, args.budget, out=args.out)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}")
        return 2
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
