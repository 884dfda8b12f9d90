"""Fixtures more than one test module uses."""

from __future__ import annotations

import contextlib
import json
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from stable_baselines3 import PPO

import advgym  # noqa: F401  (registers the env ids)
from advgym import AVFDataCallback, AVFTrainer, FailureDataset, make_training_env
from advgym.engine.episode_log import EpisodeLog


@pytest.fixture(scope="session")
def synthetic_run_factory(tmp_path_factory: pytest.TempPathFactory) -> Callable[[dict[str, Any]], Path]:
    """``make(env_kwargs)``: a run directory on Synthetic-v0 with those kwargs (≈ 5 s), made once per session.

    PPO with the callback for 2048 one-step episodes (8 sub-envs, seed 0), ``model.zip`` and an AVF
    fitted on the recorded data in ``avf/``. Modules asking for the same kwargs share the directory,
    so a test must not write into it.
    """
    runs: dict[str, Path] = {}

    def make(env_kwargs: dict[str, Any]) -> Path:
        key = json.dumps(env_kwargs, sort_keys=True)
        if key not in runs:
            torch.set_num_threads(1)
            run = tmp_path_factory.mktemp("synthetic-run")
            env = make_training_env("advgym/Synthetic-v0", n_envs=8, seed=0, env_kwargs=env_kwargs)
            model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, n_epochs=1, seed=0, device="cpu",
                        policy_kwargs={"net_arch": [8]})  # fmt: skip
            model.learn(2048, callback=AVFDataCallback(run))
            model.save(run / "model.zip")
            AVFTrainer("mlp", max_steps=300, seed=0).fit(FailureDataset.load(run / "dataset")).save(run / "avf")
            runs[key] = run
        return runs[key]

    return make


@pytest.fixture
def ctrl_c_after() -> Callable[[int], contextlib.AbstractContextManager[None]]:
    """``with ctrl_c_after(n): ...``: the episode log raises KeyboardInterrupt, as Ctrl-C would, right after its n-th
    append inside the block (the episode written), and appends as usual after it."""

    @contextlib.contextmanager
    def interrupting(n: int) -> Iterator[None]:
        original = EpisodeLog.append
        appended = 0

        def append_then_interrupt(self: EpisodeLog, *a: object, **k: object) -> None:
            nonlocal appended
            original(self, *a, **k)  # type: ignore[arg-type]
            appended += 1
            if appended == n:
                raise KeyboardInterrupt

        EpisodeLog.append = append_then_interrupt  # type: ignore[method-assign]
        try:
            yield
        finally:
            EpisodeLog.append = original  # type: ignore[method-assign]

    return interrupting


def default_sigint() -> None:
    """``preexec_fn`` for a child a test Ctrl-C's: SIGINT back to its default, so the child's Python turns it into
    KeyboardInterrupt as under a terminal. A shell without job control starts a background job (``cmd &``, CI's
    runner, ``nohup``) with SIGINT ignored, and a child inherits that: Python then installs no handler for it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
