"""What a training run's episodes started from: P_X component and source, per stretch of training.

For each agent directory (or run directory) with a ``dataset/``, the episodes are binned by the
timestep they ended at (``--bin`` steps each). Per bin: the episodes, the share of each P_X
component (the training env's ``component_of``: e.g. the humanoid's ``nominal`` jolts and ``hard``
shoves), the share started from the AVF curriculum's proposal (``source`` 1, see
:class:`advgym.AVFCurriculumCallback`), each component's share among the proposal's starts, and
each component's training failure rate (exploration noise on, so above the final agent's)::

    python benchmarks/curriculum_mix.py examples/agents/humanoid_curriculum_s0 \\
        examples/agents/humanoid_curriculum_a2_s0 examples/agents/humanoid_hard10_s0 --name humanoid

Writes ``benchmarks/results/curriculum_mix_<name>.{md,json}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from advgym.wrappers import EnvSource
from harness.agent_pools import relative
from harness.agents import RESULTS

import advgym  # noqa: F401  (registers the advgym/* envs)
from advgym.data.dataset import FailureDataset, atomic_write_json
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper


def mix(directory: Path, bin_steps: int) -> dict[str, Any]:
    """Per ``bin_steps`` of training: episodes, component shares (all; the proposal's), source share, failure rates."""
    dataset = FailureDataset.load(directory / "dataset")
    meta = dataset.meta
    where = directory / "dataset" / "meta.json"  # a data file: it may name no code
    source = EnvSource(env_id=f"{where}: env_id", env_config=f"{where}: env_config")
    env = EnvSpec(env_id=meta["env_id"], kwargs=dict(meta.get("env_config") or {}), source=source).make()
    labels = np.asarray(get_initial_condition_wrapper(env).component_of(np.asarray(dataset.x, dtype=np.float64)))
    env.close()
    names = sorted(set(labels.tolist()))
    steps = np.asarray(dataset.timestep)
    failure = np.asarray(dataset.failure, dtype=bool)
    proposal = np.zeros(len(dataset), dtype=bool) if dataset.source is None else np.asarray(dataset.source) == 1
    bins = []
    for start in range(0, int(steps.max()) + 1, bin_steps):
        rows = (steps >= start) & (steps < start + bin_steps)
        n, n_prop = int(rows.sum()), int((rows & proposal).sum())
        if n == 0:
            continue
        row: dict[str, Any] = {"from": start, "to": start + bin_steps, "episodes": n, "proposal": n_prop / n}
        for name in names:
            component = rows & (labels == name)
            k = int(component.sum())
            row[name] = {
                "share": k / n,
                "share_of_proposal": int((component & proposal).sum()) / n_prop if n_prop else None,
                "episodes": k,
                "failure_rate": float(failure[component].mean()) if k else None,
            }
        bins.append(row)
    return {"directory": relative(directory), "env_id": meta["env_id"], "env_config": meta.get("env_config") or {},
            "components": names, "bins": bins}  # fmt: skip


def _pct(v: float | None, digits: int = 1) -> str:
    return "—" if v is None else f"{100 * v:.{digits}f}%"


def markdown(results: list[dict[str, Any]], command: str) -> str:
    lines = ["# Where the training episodes started: P_X component and source", "", f"`{command}`.", ""]
    for r in results:
        names = r["components"]
        lines += [f"## `{r['directory']}`", "", f"Training env: `{r['env_id']}` with `{r['env_config']}`.", ""]
        header = ["timesteps", "episodes", "from the proposal"]
        header += [f"{c}: share (of the proposal's)" for c in names] + [f"{c}: training failure rate" for c in names]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for b in r["bins"]:
            cells = [f"{b['from'] / 1e6:g}M–{b['to'] / 1e6:g}M", f"{b['episodes']:,}", _pct(b["proposal"])]
            cells += [f"{_pct(b[c]['share'])} ({_pct(b[c]['share_of_proposal'])})" for c in names]
            cells += [_pct(b[c]["failure_rate"]) for c in names]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines.append(
        "Bins by the timestep each episode ended at. Component: the training env wrapper's `component_of(x)`; "
        "proposal: `source` 1 in the dataset (the AVF curriculum's q ∝ f^α·P_X), else P_X. Failure rates are "
        "training episodes', with the run's exploration noise. See `benchmarks/curriculum_mix.py`."
    )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directories", nargs="+", type=Path, help="agent or run directories with a dataset/")
    parser.add_argument("--name", required=True, help="results name: benchmarks/results/curriculum_mix_<name>.*")
    parser.add_argument("--bin", type=int, default=1_000_000, help="training timesteps per bin (default 1M)")
    args = parser.parse_args(argv)
    if args.bin <= 0:
        parser.error(f"--bin must be a positive number of timesteps, got {args.bin}")
    for directory in args.directories:
        if not (directory / "dataset").is_dir():
            parser.error(f"{directory} has no dataset/ directory")
    results = [mix(d, args.bin) for d in args.directories]
    command = "python benchmarks/curriculum_mix.py " + " ".join(relative(d) for d in args.directories)
    command += f" --name {args.name}" + (f" --bin {args.bin}" if args.bin != 1_000_000 else "")
    atomic_write_json(RESULTS / f"curriculum_mix_{args.name}.json", {"command": command, "runs": results})
    text = markdown(results, command)
    (RESULTS / f"curriculum_mix_{args.name}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
