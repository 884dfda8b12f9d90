"""Small helpers shared by the example scripts: a dataclass config parsed from the command line, run."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from advgym.wrappers.config import loads_json
from stable_baselines3.common.vec_env import VecNormalize

T = TypeVar("T")


def parse_config(cls: type[T], argv: list[str] | None = None) -> T:
    """Parse ``--field value`` options for every field of dataclass ``cls`` (help from field metadata)."""
    parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().splitlines()[0])
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        default = f.default
        flag = "--" + f.name.replace("_", "-")
        help_text = f"{f.metadata.get('help', '')} (default: {default})"
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        else:
            parser.add_argument(
                flag, type=type(default) if default is not None else str, default=default, help=help_text
            )
    return cls(**vars(parser.parse_args(argv)))


def run(main: Callable[[T], Any], cls: type[T], argv: list[str] | None = None) -> None:
    """Parse ``cls`` from the command line and call ``main`` on it, as a script's ``__main__`` does.

    A bad option or input (``ValueError``, ``FileNotFoundError``, a Gymnasium error) ends in one line
    and exit code 2; Ctrl-C in one line and exit code 130, after ``main``'s own clean-up has kept
    what was recorded.
    """
    import gymnasium as gym

    config = parse_config(cls, argv)
    try:
        main(config)
    except KeyboardInterrupt:
        run_dir = getattr(config, "run_dir", None)
        where = f" in {run_dir}" if run_dir else ""
        print(f"interrupted: the episodes recorded so far are kept{where}", file=sys.stderr)
        raise SystemExit(130) from None
    except (ValueError, FileNotFoundError, gym.error.Error) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def json_option(text: str, flag: str) -> Any:
    """Return the JSON value of option ``flag``, or raise a ``ValueError`` that names it."""
    return loads_json(text, flag)  # strict: no NaN or Infinity, no key given twice


def new_run_dir(run_dir: Path) -> None:
    """Refuse a run directory that already holds a run: a second run would mix its episodes with the first's."""
    held = [name for name in ("dataset", "checkpoints", "model.zip", "curriculum") if (run_dir / name).exists()]
    if held:
        raise ValueError(
            f"{run_dir} already holds a run ({', '.join(held)}): give a new --run-dir, or delete this one to start over"
        )


def save_config(config: Any, run_dir: Path) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))


def save_vec_normalize(vec_normalize: VecNormalize, path: Path) -> None:
    """Save VecNormalize's running statistics as arrays (no pickle), for resuming training."""
    rms = {"obs": vec_normalize.obs_rms, "ret": vec_normalize.ret_rms}
    arrays = {f"{k}_{a}": np.asarray(getattr(r, a)) for k, r in rms.items() for a in ("mean", "var", "count")}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def load_vec_normalize(vec_normalize: VecNormalize, path: Path) -> None:
    with np.load(path, allow_pickle=False) as data:
        for k, r in {"obs": vec_normalize.obs_rms, "ret": vec_normalize.ret_rms}.items():
            r.mean, r.var, r.count = data[f"{k}_mean"], data[f"{k}_var"], float(data[f"{k}_count"])


def drop_shards_after(dataset_dir: Path, num_timesteps: int) -> None:
    """Drop the episodes recorded after ``num_timesteps`` (a resumed run records them again), shard by shard."""
    for shard in sorted(dataset_dir.glob("shard-*.npz")):
        with np.load(shard, allow_pickle=False) as data:
            keep = data["timestep"] <= num_timesteps
            if keep.all():
                continue
            arrays = {k: data[k][keep] for k in data.files}
        if keep.any():
            np.savez(shard.with_suffix(".tmp.npz"), **arrays)
            shard.with_suffix(".tmp.npz").replace(shard)
        else:
            shard.unlink()
