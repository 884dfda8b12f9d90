"""p against training cost: the failure probability of every checkpoint of one or more training runs.

Where an agent's target is out of reach, the measured curve of p against training cost says so.
This measures it with plain Monte Carlo (:class:`advgym.VMCEstimator`, the same
x and episode seeds for every policy at one ``--seed``) under the domain's default P_X (or
``--env-config``), for each checkpoint in a run's ``checkpoints/index.json`` and its ``model.zip``:

    taskset -c 0 python benchmarks/p_curve.py examples/agents/humanoid_evalpx_s0 --episodes 3000 --name humanoid_evalpx

Results go to ``benchmarks/results/p_curve_<name>.{json,md,png}``, rewritten after every policy; a run
that stops resumes where it stopped (a policy is measured again only if its file's SHA-256, the
episodes, the seed or the env configuration changed; a file already measured with the same
settings in another ``p_curve_*.json`` there is taken from it). ``--watch SECONDS`` keeps polling the run
directories for new checkpoints (a training run still writing them) until ``model.zip`` of each is
measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from harness.agent_pools import relative
from harness.agents import RESULTS, agent_info
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import advgym
from advgym.common.hashing import file_sha256
from advgym.data.checkpoints import index_path, read_index
from advgym.data.dataset import FailureDataset, atomic_write_json, read_meta
from advgym.engine.envs import EnvSpec
from advgym.estimation import RolloutOptions, VMCEstimator


def policies(run_dir: Path) -> list[tuple[Path, int]]:
    """The run's checkpoints and final model, as (policy file, training timesteps), oldest first."""
    out: list[tuple[Path, int]] = []
    directory = run_dir / "checkpoints"
    if index_path(directory).is_file():
        out = [(directory / e.name, e.timesteps) for e in read_index(directory) if (directory / e.name).is_file()]
    final = run_dir / "model.zip"
    if final.is_file():
        total = agent_info(final)["timesteps"]  # the run's config.json total_timesteps (0: none given)
        if total <= 0:
            raise ValueError(f"{run_dir / 'config.json'} gives no total_timesteps for {final}")
        out = [item for item in out if item[1] != total] + [(final, total)]
    return sorted(out, key=lambda item: item[1])


def measure(policy: Path, env_id: str, env_config: dict[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """VMC on ``policy``: p, its Clopper–Pearson interval, failures and episodes, wall time."""
    start = time.time()
    spec = EnvSpec(env_id=env_id, kwargs=env_config)
    est = VMCEstimator().estimate(
        str(policy), spec.make, episodes=episodes, seed=seed, rollout=RolloutOptions(workers=1, progress=False)
    )
    return {
        "p": est.p,
        "ci_low": est.ci_low,
        "ci_high": est.ci_high,
        "failures": est.failures,
        "episodes": est.episodes,
        "seconds": round(time.time() - start, 1),
    }


def training_failures(rows: list[dict[str, Any]], run_dir: Path) -> list[dict[str, Any]]:
    """Each row (oldest first) with ``training_failures``: [failed, episodes] of the run's recorded
    training episodes that ended after the previous row's timestep and by its own (the agents being
    trained, with their exploration noise, under the training P_X)."""
    data = FailureDataset.load(run_dir / "dataset")
    previous = -1
    for row in rows:
        inside = (data.timestep > previous) & (data.timestep <= row["timesteps"])
        row["training_failures"] = [int(data.failure[inside].sum()), int(inside.sum())]
        previous = row["timesteps"]
    return rows


def markdown(results: dict[str, Any]) -> str:
    """The curve as a table per run, with the span of p across its policies."""
    lines = [
        "# p against training cost",
        "",
        f"`{results['command']}` (advgym {results['advgym']}). Each policy: plain Monte Carlo under "
        f"{results['env_config'] or 'the domain default P_X'}, {results['episodes']} episodes at seed "
        f"{results['seed']} (the same x and episode seeds for every policy), 95 % Clopper–Pearson intervals.",
        "",
    ]
    for run, rows in results["runs"].items():
        lines += [f"## `{run}`", ""]
        config = results.get("configs", {}).get(run)
        if config:
            lines += [f"Trained with (its `config.json`): `{json.dumps(config, sort_keys=True)}`.", ""]
        lines += [
            "| timesteps | policy | p [95 % CI] | failures / episodes | 1/p | training episodes failed since the "
            "previous policy | s |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in rows:
            inv = f"{1 / row['p']:,.0f}" if row["p"] > 0 else "> " + f"{1 / row['ci_high']:,.0f}"
            train = row.get("training_failures")
            rate = f"{train[0] / train[1]:.1%} ({train[0]} / {train[1]})" if train and train[1] else "—"
            lines.append(
                f"| {row['timesteps']:,} | `{row['policy']}` | {row['p']:.3g} [{row['ci_low']:.3g}, "
                f"{row['ci_high']:.3g}] | {row['failures']} / {row['episodes']} | {inv} | {rate} | "
                f"{row['seconds']:.0f} |"
            )
        seen = [r for r in rows if r["p"] > 0]
        if len(seen) >= 2:
            hi, lo = max(seen, key=lambda r: r["p"]), min(seen, key=lambda r: r["p"])
            lines += [
                "",
                f"Span of p across these policies: {hi['p'] / lo['p']:.1f}× (the point estimates, "
                f"{hi['timesteps']:,} against {lo['timesteps']:,} steps); by the intervals at least "
                f"{max(hi['ci_low'] / lo['ci_high'], 1.0):.1f}×.",
            ]
        lines.append("")
    return "\n".join(lines)


def write(results: dict[str, Any], out: Path) -> None:
    """``out``.json, .md and .png, each replaced whole."""
    atomic_write_json(out.with_suffix(".json"), results)
    out.with_suffix(".md").write_text(markdown(results))
    plot(results, out.with_suffix(".png"))


def plot(results: dict[str, Any], path: Path) -> None:
    """p (log scale) with its 95 % interval against training steps, one line per run."""
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot()
    for run, rows in results["runs"].items():
        t = np.array([r["timesteps"] for r in rows], dtype=float)
        p = np.array([r["p"] for r in rows])
        err = np.array([p - [r["ci_low"] for r in rows], [r["ci_high"] for r in rows] - p])
        ax.errorbar(t, p, yerr=err, marker="o", capsize=3, label=run)
    ax.set_xlabel("training steps")
    ax.set_ylabel("p under P_X (95 % CI)")
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110, bbox_inches="tight")


def measured_elsewhere(results_dir: Path, settings: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Rows of every ``p_curve_*.json`` in ``results_dir`` measured with the same settings, by file hash."""
    known: dict[str, dict[str, Any]] = {}
    for other in sorted(results_dir.glob("p_curve_*.json")):
        data = json.loads(other.read_text())
        if all(data.get(k) == v for k, v in settings.items()):
            known.update((row["sha256"], row) for rows in data["runs"].values() for row in rows)
    return known


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", help="run directories (checkpoints/index.json, model.zip)")
    parser.add_argument("--name", required=True, help="results name: benchmarks/results/p_curve_<name>.*")
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env-config", default="{}", help="JSON gym.make kwargs (default: the domain's defaults)")
    parser.add_argument("--watch", type=float, default=0.0, help="poll for new checkpoints every this many seconds")
    parser.add_argument(
        "--results", default=str(RESULTS), help="directory of the results (default: benchmarks/results)"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    env_config = json.loads(args.env_config)
    out = Path(args.results) / f"p_curve_{args.name}"
    path = out.with_suffix(".json")
    results: dict[str, Any] = json.loads(path.read_text()) if path.is_file() else {}
    settings = {"episodes": args.episodes, "seed": args.seed, "env_config": env_config}
    if any(results.get(k) != v for k, v in settings.items()):
        results = {**settings, "runs": {}}
    results.update(command="python benchmarks/p_curve.py " + " ".join(argv or sys.argv[1:]), advgym=advgym.__version__)
    while True:
        pending = False
        for run_dir in map(Path, args.run_dirs):
            if not run_dir.is_dir():
                raise FileNotFoundError(f"run directory {run_dir} does not exist")
            env_id = read_meta(run_dir / "dataset")["env_id"]
            key = relative(run_dir)
            if (run_dir / "config.json").is_file():
                results.setdefault("configs", {})[key] = json.loads((run_dir / "config.json").read_text())
            rows = {row["sha256"]: row for row in results["runs"].get(key, [])}
            # The same file measured under another name (another run directory, or another results file).
            known = measured_elsewhere(out.parent, settings)
            known.update((row["sha256"], row) for other in results["runs"].values() for row in other)
            for policy, timesteps in policies(run_dir):
                sha = file_sha256(policy)
                if sha in rows:
                    continue
                if sha in known:
                    rows[sha] = {**known[sha], "timesteps": timesteps, "policy": policy.name}
                    continue
                row = rows[sha] = {
                    "timesteps": timesteps,
                    "policy": policy.name,
                    "sha256": sha,
                    **measure(policy, env_id, env_config, args.episodes, args.seed),
                }
                results["runs"][key] = sorted(rows.values(), key=lambda r: r["timesteps"])
                write(results, out)  # after every measurement: a stopped run loses at most the one in progress
                print(
                    f"{key} {timesteps:,}: p = {row['p']:.3g} [{row['ci_low']:.3g}, {row['ci_high']:.3g}] "
                    f"({row['failures']}/{row['episodes']}), {row['seconds']:.0f} s",
                    flush=True,
                )
            results["runs"][key] = training_failures(sorted(rows.values(), key=lambda r: r["timesteps"]), run_dir)
            write(results, out)
            pending |= not (run_dir / "model.zip").is_file()
        if not (args.watch and pending):
            return 0
        time.sleep(args.watch)


if __name__ == "__main__":
    raise SystemExit(main())
