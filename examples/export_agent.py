"""Copy a training run directory into a small, committable agent directory.

Keeps the final model (and its ``.obs_norm.npz``), the configuration, a few checkpoints and the
training-time dataset (x stored as float32 to halve its size), and leaves out the TensorBoard log and
the resume state. If training was stopped before ``total_timesteps``, progress θ is recomputed
against the steps actually trained, so that progress 1 is the exported final model.

    python examples/export_agent.py runs/humanoid examples/agents/humanoid --checkpoints 4
    python examples/export_agent.py runs/humanoid examples/agents/humanoid --keep 250000,1250000,3000000 \
        --eval-env-config '{}'   # evaluate under the domain's default P_X, not the training one
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np

from advgym.data.checkpoints import index_path, read_index, write_index
from advgym.data.dataset import FailureDataset, write_meta, write_shard
from advgym.data.rundir import write_evaluation_config
from advgym.data.theta import theta_index


def export(
    run_dir: Path,
    out_dir: Path,
    checkpoints: int,
    keep_timesteps: list[int] | None = None,
    eval_env_config: dict | None = None,
) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    # curriculum/refits.json: the AVF curriculum's refit log (AVFCurriculumCallback), without its AVF files.
    for name in ("model.zip", "model.obs_norm.npz", "config.json", "curriculum/refits.json"):
        if (run_dir / name).is_file():
            (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(run_dir / name, out_dir / name)
    dataset = FailureDataset.load(run_dir / "dataset")
    trained = int(dataset.timestep.max())
    dataset.theta[:, theta_index(dataset.theta_names, "progress")] = np.minimum(dataset.timestep / trained, 1.0)
    dataset.meta["total_timesteps"] = trained
    arrays = dataset.arrays()
    arrays["x"] = arrays["x"].astype(np.float32)
    (out_dir / "dataset").mkdir(exist_ok=True)
    for old in (out_dir / "dataset").glob("shard-*.npz"):
        old.unlink()
    write_shard(out_dir / "dataset" / "shard-000000.npz", arrays)
    write_meta(out_dir / "dataset", dataset.meta)
    source = run_dir / "checkpoints"
    if index_path(source).is_file() and checkpoints > 0:
        index = read_index(source)
        if keep_timesteps:
            missing = sorted(set(keep_timesteps) - {e.timesteps for e in index})
            if missing:
                raise SystemExit(f"error: {index_path(source)} has no checkpoint at timesteps {missing}")
            keep = [e for e in index if e.timesteps in keep_timesteps]
        else:
            keep = [index[int(i)] for i in np.unique(np.linspace(0, len(index) - 1, checkpoints).round())]
        (out_dir / "checkpoints").mkdir(exist_ok=True)
        for stale in (out_dir / "checkpoints").glob("ckpt-*"):  # from an earlier export
            stale.unlink()
        for entry in keep:
            for src in source.glob(entry.name.removesuffix(".zip") + ".*"):
                shutil.copy2(src, out_dir / "checkpoints" / src.name)
        write_index(out_dir / "checkpoints", [replace(e, progress=min(e.timesteps / trained, 1.0)) for e in keep])
    if eval_env_config is not None:  # the P_X to evaluate under, when it is not the one trained on
        write_evaluation_config(out_dir, eval_env_config)
    failures = int(dataset.failure.sum())
    print(f"exported {len(dataset)} episodes ({failures} failures) trained for {trained} steps to {out_dir}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--checkpoints", type=int, default=4, help="checkpoints kept, spread evenly (default: 4)")
    parser.add_argument(
        "--keep", default="", help="comma-separated timesteps of the checkpoints to keep (instead of --checkpoints)"
    )
    parser.add_argument(
        "--eval-env-config",
        help="JSON env configuration to evaluate under (written to evaluation.json), e.g. '{}' for the defaults",
    )
    args = parser.parse_args()
    keep = [int(t) for t in args.keep.split(",") if t.strip()]
    eval_config = json.loads(args.eval_env_config) if args.eval_env_config is not None else None
    export(args.run_dir, args.out_dir, args.checkpoints, keep, eval_config)
