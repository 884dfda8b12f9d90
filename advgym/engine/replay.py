"""Re-run one episode from its initial condition x and seed, optionally recording a video of it.

Episode (x, seed) of a deterministic policy (or a stochastic one, whose action sampling is seeded
by the episode seed) is the same episode, bit for bit, every time: :func:`replay_episode` runs it
exactly as a rollout worker did (same env construction, one torch thread), so a failure reported by
an adversary or estimator fails again here.

Example:
    >>> from advgym.engine.replay import replay_episode
    >>> x = [0.5, 0.5, 0.05, 0.5]
    >>> outcome = replay_episode("runs/cartpole/model.zip", "advgym/CartPole-v0", x, seed=3)  # doctest: +SKIP
    >>> outcome.failure  # doctest: +SKIP
    True

"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from advgym.common.text import shell_join
from advgym.engine.envs import EnvSpec, get_initial_condition_wrapper
from advgym.engine.episode import EpisodeOutcome, run_episode
from advgym.engine.policies import load_policy
from advgym.engine.rendering import check_mujoco_rendering
from advgym.wrappers import USER, EnvSource

VIDEO_SUFFIXES = (".gif", ".mp4", ".webm", ".avi", ".mkv", ".mov")


MIN_GIF_FRAME_S = 0.02
"""The shortest GIF frame delay browsers honour: Chromium and Firefox show delays under 20 ms as 100 ms."""
MIN_CLIP_S = 3.0
"""A GIF of a failure over in less simulated time than this [s] plays slowed down to last this long."""
FINAL_FRAME_S = 1.0
"""How long a GIF holds its last frame (the failure) before it loops."""


class FrameRecorder(gym.Wrapper):
    """Keep the frames the env renders (``rgb_array``): after the reset, and every simulation frame of every step.

    A step of most envs is one simulation frame, rendered after it. highway-env simulates
    ``simulation_frequency / policy_frequency`` frames per step (5 in highway-fast) and renders the
    intermediate ones through the recorder it is given with its ``set_record_video_wrapper`` hook
    (it calls the recorder's ``_capture_frame``, as it does Gymnasium's ``RecordVideo``), so a crash
    in the first policy step is five frames, not one. Rendering reads the simulation and never
    changes it: the recorded episode is the episode.

    Args:
        env: The env, made with ``render_mode="rgb_array"``.
        stride: Keep every ``stride``-th simulation frame (the reset's first) and always the last one,
            the episode's end; the others are not rendered at all.

    """

    def __init__(self, env: gym.Env, stride: int = 1) -> None:
        super().__init__(env)
        if stride < 1:
            raise ValueError(f"stride must be a positive integer, got {stride!r}")
        self.stride = stride
        self.frames: list[np.ndarray] = []
        self.simulation_frames = 0
        """Simulation frames so far, the reset's included (rendered or not)."""
        hook = getattr(env.unwrapped, "set_record_video_wrapper", None)
        if callable(hook):
            hook(self)  # highway-env: calls self._capture_frame() at each intermediate simulation frame
        self.frames_per_sec = simulation_rate(env)
        """Simulated frames per second: the recorded frames are ``stride`` of them apart."""
        self._last_rendered = -1

    def _capture_frame(self) -> None:
        self.simulation_frames += 1
        if (self.simulation_frames - 1) % self.stride == 0:
            self._render()

    def _render(self) -> None:
        frame = self.env.render()
        if frame is not None:
            self.frames.append(np.asarray(frame))
            self._last_rendered = self.simulation_frames

    def reset(self, **kwargs: Any) -> Any:
        result = self.env.reset(**kwargs)
        self.simulation_frames = 0
        self.frames.clear()
        self._capture_frame()
        return result

    def step(self, action: Any) -> Any:
        result = self.env.step(action)
        self._capture_frame()
        terminated, truncated = result[2], result[3]
        if (terminated or truncated) and self._last_rendered != self.simulation_frames:
            self._render()  # the end of the episode, the failure, is always shown
        return result


def simulation_rate(env: gym.Env) -> float:
    """Simulated frames per second of ``env``: what plays a :class:`FrameRecorder`'s frames in real time.

    highway-env: its ``simulation_frequency``; MuJoCo and others with a ``dt`` (seconds per step):
    ``1 / dt``; else the env's ``metadata["render_fps"]`` (CartPole: 50, its ``tau`` of 0.02 s), else 30.
    """
    unwrapped = env.unwrapped
    config = getattr(unwrapped, "config", None)
    if callable(getattr(unwrapped, "set_record_video_wrapper", None)) and isinstance(config, dict):
        return float(config["simulation_frequency"])
    dt = getattr(unwrapped, "dt", None)
    if isinstance(dt, (int, float)) and dt > 0:
        return 1.0 / float(dt)
    return float(env.metadata.get("render_fps") or 30)


def frame_stride(fps: float, max_fps: float = 1 / MIN_GIF_FRAME_S) -> int:
    """Show every k-th of frames at ``fps``, the smallest k with ``fps / k <= max_fps`` (default: what a GIF can show).

    Example:
        >>> frame_stride(200 / 3), frame_stride(50.0), frame_stride(5.0)  # MuJoCo Humanoid, CartPole, highway-fast
        (2, 1, 1)

    """
    return max(1, int(np.ceil(fps / max_fps - 1e-9)))


def slow_motion(n_frames: int, fps: float) -> float:
    """How much slower than real time a GIF of ``n_frames`` at ``fps`` plays: 1, or more for a failure over fast.

    A failure over in less than :data:`MIN_CLIP_S` simulated seconds (a highway crash one policy step
    after the start: 6 frames at 5 Hz) would flash past; it is played slowed to last :data:`MIN_CLIP_S`,
    and its caption says by how much.
    """
    seconds = (n_frames - 1) / fps
    return 1.0 if n_frames < 2 or seconds >= MIN_CLIP_S else MIN_CLIP_S / seconds


def gif_schedule(n_frames: int, fps: float) -> tuple[list[int], list[int]]:
    """Which of ``n_frames`` frames at ``fps`` a GIF shows, and each one's delay in milliseconds.

    GIF delays are whole centiseconds and browsers slow any under :data:`MIN_GIF_FRAME_S`, so frames
    faster than that are thinned to every k-th (the last one, the failure, always kept) with a delay of
    k frames, rounded to 10 ms; the last frame is held :data:`FINAL_FRAME_S`. The GIF plays in real
    time, or :func:`slow_motion` times slower for a failure over in less than :data:`MIN_CLIP_S`.

    Example:
        >>> keep, delays = gif_schedule(301, fps=200 / 3)  # MuJoCo Humanoid, 4.5 s: every 2nd frame, 30 ms each
        >>> keep[:3], delays[:2], delays[-1]
        ([0, 2, 4], [30, 30], 1000)
        >>> gif_schedule(6, fps=5.0)  # highway-fast, a crash one policy step in: 1 s shown in 3 s
        ([0, 1, 2, 3, 4, 5], [600, 600, 600, 600, 600, 1000])

    """
    if n_frames < 1:
        return [], []
    stride = frame_stride(fps)
    keep = list(range(n_frames - 1, -1, -stride))[::-1]
    slower = slow_motion(n_frames, fps)
    delay = max(10, round(100 * stride * slower / fps) * 10)
    delays = [delay] * len(keep)
    delays[-1] = max(delay, int(FINAL_FRAME_S * 1000))
    return keep, delays


def write_video(
    path: str | os.PathLike[str], frames: list[np.ndarray], fps: float, max_width: int | None = None
) -> Path:
    """Write RGB ``frames`` taken at ``fps`` to play in real time: a ``.gif`` with Pillow, other formats with ffmpeg.

    A GIF follows :func:`gif_schedule`; ``max_width`` scales wider frames down (keeping the aspect ratio).
    """
    path = Path(path)
    if not frames:
        raise ValueError(f"no frames to write to {path}: the env rendered nothing")
    try:
        import imageio.v2 as imageio
    except ImportError as e:
        raise ImportError("writing a video needs imageio: pip install imageio") from e
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        keep, delays = gif_schedule(len(frames), fps)
        _write_gif(path, [_scaled(frames[i], max_width) for i in keep], delays)
        return path
    images = [_scaled(f, max_width) for f in frames]
    try:
        imageio.mimwrite(path, list(np.stack(images)), fps=fps, macro_block_size=1)
    except Exception as e:  # imageio raises many kinds when no ffmpeg plugin is installed
        raise ValueError(
            f"cannot write the video {path} ({type(e).__name__}: {e}); {path.suffix} needs ffmpeg: "
            "pip install imageio-ffmpeg, or write a .gif"
        ) from e
    return path


GIF_COLOURS = 64
"""Colours of a GIF's one palette."""


def _write_gif(path: Path, images: list[np.ndarray], delays: list[int]) -> None:
    """One palette for every frame, from a sample of them and the last (where a crash turns cars red), undithered.

    Pillow's default (an adaptive palette per frame, dithered) makes a frame's flat colours noise that
    does not compress: a MuJoCo Humanoid GIF is 40 % smaller this way (4.6 against 7.8 kB a frame).
    Maximum coverage keeps a small object's colour (median cut turns the humanoid grey at 64 colours).
    """
    from PIL import Image

    sample = [*images[:: max(1, len(images) // 15)], images[-1]]
    palette = Image.fromarray(np.concatenate(sample, axis=0)).quantize(
        GIF_COLOURS, method=Image.Quantize.MAXCOVERAGE, dither=Image.Dither.NONE
    )
    frames = [Image.fromarray(image).quantize(palette=palette, dither=Image.Dither.NONE) for image in images]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=delays, loop=0, optimize=False)


def _scaled(frame: np.ndarray, max_width: int | None) -> np.ndarray:
    image = np.asarray(frame, dtype=np.uint8)
    if max_width is None or image.shape[1] <= max_width:
        return image
    from PIL import Image

    height = max(1, round(image.shape[0] * max_width / image.shape[1]))
    return np.asarray(Image.fromarray(image).resize((max_width, height), Image.Resampling.LANCZOS))


@dataclass
class Recording:
    """One replayed episode and the frames it rendered (:func:`record_episode`)."""

    outcome: EpisodeOutcome
    frames: list[np.ndarray]
    """Every simulation frame, the reset's first (``rgb_array``, height × width × 3)."""
    frames_per_sec: float
    """Recorded frames per simulated second: the rate that plays them in real time (the last may come sooner)."""
    simulation_frames: int
    """Simulation frames of the episode, the reset's included (every ``stride``-th recorded, and the last)."""
    simulation_rate: float
    """Simulated frames per second (:func:`simulation_rate`)."""


def replay_episode(
    policy: Any,
    env_id: str,
    initial_condition: Any,
    seed: int,
    env_config: dict[str, Any] | None = None,
    deterministic: bool = True,
    video: str | os.PathLike[str] | None = None,
    device: str = "cpu",
    *,
    source: EnvSource = USER,
) -> EpisodeOutcome:
    """Run one episode of ``policy`` in ``gym.make(env_id, **env_config)`` from x with ``seed``.

    Args:
        policy: A :class:`~advgym.policies.Policy` as :func:`advgym.zoo.build_policy` builds it (what the
            evaluation ran), or an SB3 ``.zip`` path, model or callable, loaded as
            :func:`~advgym.policies.load_policy` loads it (without what an rl-zoo3 folder adds).
        env_id: The env id.
        initial_condition: x.
        seed: The episode seed.
        env_config: Keyword arguments for ``gym.make`` (the wrapper configuration of the run).
        deterministic: Deterministic actions (else sampled, seeded by ``seed``).
        video: If given, a ``.gif`` or ``.mp4`` path to record the episode to (``render_mode="rgb_array"``),
            every simulation frame, in real time (:func:`write_video`).
        device: Torch device for the policy.
        source: Which data file named ``env_id`` and ``env_config`` (e.g. a ``failures.csv`` row), if one did:
            what a file names may not choose code (:class:`~advgym.wrappers.registry.UntrustedCodeError`).

    Raises:
        UntrustedCodeError: a data file (``source``) names a module or an entry point.
        ValueError: x does not fit the env, the policy does not fit the env, or the video cannot be written.

    """
    if video is None:
        return _run(
            policy, env_id, initial_condition, seed, env_config, deterministic, device, render=False, source=source
        ).outcome
    if Path(video).suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"video file {video} should end in one of {', '.join(VIDEO_SUFFIXES)}")
    gif = Path(video).suffix.lower() == ".gif"  # a GIF shows at most 50 frames a second: render no more
    recording = record_episode(policy, env_id, initial_condition, seed, env_config, deterministic, device,
                               max_fps=1 / MIN_GIF_FRAME_S if gif else None, source=source)  # fmt: skip
    write_video(video, recording.frames, recording.frames_per_sec)
    return recording.outcome


def record_episode(
    policy: Any,
    env_id: str,
    initial_condition: Any,
    seed: int,
    env_config: dict[str, Any] | None = None,
    deterministic: bool = True,
    device: str = "cpu",
    max_fps: float | None = None,
    *,
    source: EnvSource = USER,
) -> Recording:
    """Replay episode (x, ``seed``) as :func:`replay_episode` does, rendering every simulation frame off-screen.

    ``max_fps`` (e.g. ``1 / MIN_GIF_FRAME_S`` for a GIF) renders only every k-th simulation frame
    (:func:`frame_stride`) and the last, so that at most that many frames a simulated second are drawn.

    MuJoCo renders through EGL (``MUJOCO_GL=egl`` unless set), without shadows and reflections and
    with a coarser floor (:func:`_simplify_mujoco_drawing`: drawing only, never physics).

    Raises:
        ValueError: as :func:`replay_episode`, or the env cannot render ``rgb_array`` frames.

    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen MuJoCo rendering (read when the first renderer starts)
    if "XDG_RUNTIME_DIR" not in os.environ:  # else SDL (pygame: highway-env, CartPole) prints an error line per env
        os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="advgym-xdg-")  # private (0700), as SDL wants
    return _run(policy, env_id, initial_condition, seed, env_config, deterministic, device, render=True,
                max_fps=max_fps, source=source)  # fmt: skip


def _run(
    policy: Any,
    env_id: str,
    initial_condition: Any,
    seed: int,
    env_config: dict[str, Any] | None,
    deterministic: bool,
    device: str,
    render: bool,
    max_fps: float | None = None,
    source: EnvSource = USER,
) -> Recording:
    kwargs = dict(env_config or {})
    if render:
        kwargs["render_mode"] = "rgb_array"
    try:
        env = EnvSpec(env_id=env_id, kwargs=kwargs, source=source).make()
    except TypeError as e:
        raise ValueError(f"env {env_id} does not accept the configuration {kwargs}: {e}") from e
    try:
        if render and "rgb_array" not in (env.metadata.get("render_modes") or ()):
            raise ValueError(f"env {env_id} cannot render rgb_array frames (its render modes: "
                             f"{list(env.metadata.get('render_modes') or [])})")  # fmt: skip
        if render and hasattr(env.unwrapped, "mujoco_renderer"):
            check_mujoco_rendering()  # one line if the GL backend cannot start, not MuJoCo's three tracebacks
        x = get_initial_condition_wrapper(env).validate_initial_condition(initial_condition)
        loaded = load_policy(policy, deterministic=deterministic, device=device)
        loaded.check_spaces(env)
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as the rollout workers run, so the numbers are the same
        try:
            if render:
                _simplify_mujoco_drawing(env)
            stride = 1 if max_fps is None else frame_stride(simulation_rate(env), max_fps)
            recorder = FrameRecorder(env, stride) if render else env
            outcome = run_episode(loaded, recorder, x, int(seed))
        finally:
            torch.set_num_threads(threads)
        if isinstance(recorder, FrameRecorder):
            rate = recorder.frames_per_sec
            return Recording(outcome, recorder.frames, rate / recorder.stride, recorder.simulation_frames, rate)
        return Recording(outcome, [], 0.0, 0, 0.0)
    finally:
        env.close()


def _simplify_mujoco_drawing(env: gym.Env) -> None:
    """Draw a MuJoCo model without shadows and reflections, its floor checks 5× larger (drawing only; no-op elsewhere).

    On a CPU renderer (Mesa llvmpipe) shadows and reflections are most of a frame's time: the
    Humanoid at 320×240 renders in ≈ 0.04 s a frame without them against ≈ 0.18 s with them
    (measured here). Its fine floor checker (``texrepeat`` 60), moving under a camera that follows the
    body, is most of a GIF's bytes: at ``texrepeat`` 12 a GIF is half the size.
    """
    model = getattr(env.unwrapped, "model", None)
    if model is None or not all(hasattr(model, a) for a in ("light_castshadow", "mat_reflectance", "mat_texrepeat")):
        return
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0
    np.minimum(model.mat_texrepeat, MAX_TEXREPEAT, out=model.mat_texrepeat)


MAX_TEXREPEAT = 12.0
"""The most times a MuJoCo material's texture repeats when rendered for a video (:func:`_simplify_mujoco_drawing`)."""


def replay_command(
    policy: str | Path,
    env_id: str,
    env_config: dict[str, Any],
    seed: int,
    initial_condition: Any,
    deterministic: bool = True,
) -> str:
    r"""Return the ``advgym-replay`` command line that re-runs episode (x, seed), quoted for a shell.

    Each component of x is written as the shortest string that reads back as the same float. The
    policy path is relative to the working directory when the policy lies under it (so the commands
    of a report committed with a repository work in any clone of it, run from its root), else absolute. Control
    characters are quoted as ``$'\x1b'`` (:func:`~advgym.common.text.shell_join`): safe to print, and it runs.
    """
    x = ",".join(repr(float(v)) for v in initial_condition)
    path = Path(policy).resolve()
    try:
        shown = str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        shown = str(path)
    parts = ["advgym-replay", "--policy", shown, "--env", env_id]
    if env_config:
        parts += ["--env-config", json.dumps(env_config, sort_keys=True)]
    parts += ["--seed", str(int(seed)), f"--initial-condition={x}"]
    if not deterministic:
        parts.append("--stochastic")
    return shell_join(parts)
