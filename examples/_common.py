"""Small helpers shared by the example scripts: a dataclass config parsed from the command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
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
