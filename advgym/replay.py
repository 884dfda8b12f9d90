"""Re-run one episode from its initial condition x and seed, optionally recording a video of it.

Episode (x, seed) of a deterministic policy (or a stochastic one, whose action sampling is seeded
by the episode seed) is the same episode, bit for bit, every time: :func:`replay_episode` runs it
exactly as a rollout worker did (same env construction, one torch thread), so a failure reported by
an adversary or estimator fails again here.

Example:
    >>> from advgym.replay import replay_episode
    >>> x = [0.5, 0.5, 0.05, 0.5]
    >>> outcome = replay_episode("runs/cartpole/model.zip", "advgym/CartPole-v0", x, seed=3)  # doctest: +SKIP
    >>> outcome.failure  # doctest: +SKIP
    True

"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from advgym.envs import EnvSpec, get_initial_condition_wrapper
from advgym.policies import load_policy
from advgym.rollout import EpisodeOutcome, run_episode

VIDEO_SUFFIXES = (".gif", ".mp4", ".webm", ".avi", ".mkv", ".mov")


class FrameRecorder(gym.Wrapper):
    """Keep ``env.render()`` after the reset and after every step (the env must render ``rgb_array``)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.frames: list[np.ndarray] = []

    def _capture(self) -> None:
        frame = self.env.render()
        if frame is not None:
            self.frames.append(np.asarray(frame))

    def reset(self, **kwargs: Any) -> Any:
        result = self.env.reset(**kwargs)
        self._capture()
        return result

    def step(self, action: Any) -> Any:
        result = self.env.step(action)
        self._capture()
        return result


def write_video(path: str | os.PathLike[str], frames: list[np.ndarray], fps: float) -> Path:
    """Write RGB ``frames`` with imageio: a ``.gif`` with Pillow, other formats with ffmpeg (imageio-ffmpeg)."""
    path = Path(path)
    if not frames:
        raise ValueError(f"no frames to write to {path}: the env rendered nothing")
    try:
        import imageio.v2 as imageio
    except ImportError as e:
        raise ImportError("writing a video needs imageio: pip install imageio") from e
    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames).astype(np.uint8)
    if path.suffix.lower() == ".gif":
        imageio.mimwrite(path, list(stack), duration=1000.0 / fps, loop=0)
        return path
    try:
        imageio.mimwrite(path, list(stack), fps=fps, macro_block_size=1)
    except Exception as e:  # imageio raises many kinds when no ffmpeg plugin is installed
        raise ValueError(
            f"cannot write the video {path} ({type(e).__name__}: {e}); {path.suffix} needs ffmpeg: "
            "pip install imageio-ffmpeg, or write a .gif"
        ) from e
    return path


def replay_episode(
    policy: Any,
    env_id: str,
    initial_condition: Any,
    seed: int,
    env_config: dict[str, Any] | None = None,
    deterministic: bool = True,
    video: str | os.PathLike[str] | None = None,
    device: str = "cpu",
) -> EpisodeOutcome:
    """Run one episode of ``policy`` in ``gym.make(env_id, **env_config)`` from x with ``seed``.

    Args:
        policy: An SB3 ``.zip`` path, model or callable.
        env_id: The env id.
        initial_condition: x.
        seed: The episode seed.
        env_config: Keyword arguments for ``gym.make`` (the wrapper configuration of the run).
        deterministic: Deterministic actions (else sampled, seeded by ``seed``).
        video: If given, a ``.gif`` or ``.mp4`` path to record the episode to (``render_mode="rgb_array"``).
        device: Torch device for the policy.

    Raises:
        ValueError: x does not fit the env, the policy does not fit the env, or the video cannot be written.

    """
    if video is not None:
        if Path(video).suffix.lower() not in VIDEO_SUFFIXES:
            raise ValueError(f"video file {video} should end in one of {', '.join(VIDEO_SUFFIXES)}")
        os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen MuJoCo rendering; must precede the mujoco import
    kwargs = dict(env_config or {})
    if video is not None:
        kwargs["render_mode"] = "rgb_array"
    try:
        env = EnvSpec(env_id=env_id, kwargs=kwargs).make()
    except TypeError as e:
        raise ValueError(f"env {env_id} does not accept the configuration {kwargs}: {e}") from e
    try:
        x = get_initial_condition_wrapper(env).validate_initial_condition(initial_condition)
        loaded = load_policy(policy, deterministic=deterministic, device=device)
        loaded.check_spaces(env)
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as the rollout workers run, so the numbers are the same
        try:
            recorder = FrameRecorder(env) if video is not None else env
            outcome = run_episode(loaded, recorder, x, int(seed))
        finally:
            torch.set_num_threads(threads)
        if video is not None:
            assert isinstance(recorder, FrameRecorder)
            write_video(video, recorder.frames, float(env.metadata.get("render_fps") or 30))
    finally:
        env.close()
    return outcome
