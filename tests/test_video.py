"""Off-screen rendering of episodes for the report: every simulation frame, in real time, for all three domains."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import advgym  # noqa: F401  (registers the env ids)
from advgym.engine.replay import MIN_CLIP_S, MIN_GIF_FRAME_S, record_episode, replay_episode, slow_motion, write_video

AGENTS = Path(__file__).resolve().parents[1] / "examples" / "agents"
os.environ.setdefault("MUJOCO_GL", "egl")  # for the envs rendered here directly; record_episode sets it itself


def gif_delays(path: Path) -> list[int]:
    with Image.open(path) as im:
        delays = []
        for i in range(im.n_frames):
            im.seek(i)
            delays.append(int(im.info["duration"]))
        return delays


def not_blank(frame: np.ndarray) -> bool:
    """A frame that shows something: not one flat colour (highway-env's black frames under SDL_VIDEODRIVER=dummy)."""
    return bool(frame.std() > 5 and frame.max() > 50)


@pytest.mark.parametrize("fps", [200 / 3, 50.0, 5.0])  # MuJoCo Humanoid, CartPole, highway-fast
def test_a_gif_plays_in_real_time_with_delays_browsers_honour(tmp_path: Path, fps: float) -> None:
    n = int(np.ceil(MIN_CLIP_S * fps)) + 1  # long enough to play in real time
    # Distinct frames (a moving bar), so that Pillow merges none of them.
    frames = [np.zeros((8, 64, 3), dtype=np.uint8) for _ in range(n)]
    for i, f in enumerate(frames):
        f[:, i % 64] = 255
    path = write_video(tmp_path / "v.gif", frames, fps)
    delays = gif_delays(path)
    assert min(delays) >= 1000 * MIN_GIF_FRAME_S  # browsers show shorter delays as 100 ms
    assert delays[-1] >= 1000  # the last frame, the failure, is held
    # The frames before the last play the simulated time they span, to GIF's 10 ms rounding per frame.
    step = round(max(1.0, np.ceil(MIN_GIF_FRAME_S * fps - 1e-9)))
    simulated_ms = 1000 * (len(delays) - 1) * step / fps
    assert abs(sum(delays[:-1]) - simulated_ms) <= 5 * (len(delays) - 1)
    assert len(delays) == len(range(n - 1, -1, -step))


def test_a_failure_over_in_one_policy_step_plays_slowed_to_be_seen(tmp_path: Path) -> None:
    # highway-fast's tailgater: a crash one policy step (5 simulation frames at 5 Hz) after the reset.
    frames = [np.full((8, 64, 3), 40 * i, dtype=np.uint8) for i in range(6)]
    delays = gif_delays(write_video(tmp_path / "v.gif", frames, 5.0))
    assert len(delays) == 6  # every simulation frame
    assert sum(delays[:-1]) >= 1000 * MIN_CLIP_S - 50 and delays[-1] >= 1000  # 1 s simulated, shown in 3 s
    assert slow_motion(6, 5.0) == pytest.approx(MIN_CLIP_S / 1.0) and slow_motion(16, 5.0) == 1.0


def test_highway_renders_every_simulation_frame_and_the_same_episode() -> None:
    env = gym.make("advgym/Highway-v0")
    x = env.get_wrapper_attr("sample_initial_conditions")(1, np.random.default_rng(4))[0]
    env.close()
    policy = AGENTS / "highway" / "model.zip"
    plain = replay_episode(policy, "advgym/Highway-v0", x, seed=5)
    recording = record_episode(policy, "advgym/Highway-v0", x, seed=5)
    # Rendering reads the simulation and never changes it.
    assert (recording.outcome.failure, recording.outcome.length, recording.outcome.episode_return) == (
        plain.failure, plain.length, plain.episode_return)  # fmt: skip
    # highway-fast: 1 Hz policy, 5 Hz simulation: the reset's frame and 5 per policy step, not 1.
    assert recording.frames_per_sec == recording.simulation_rate == 5.0
    assert len(recording.frames) == recording.simulation_frames == 1 + 5 * recording.outcome.length
    assert all(not_blank(f) for f in recording.frames[:: max(1, len(recording.frames) // 5)])
    assert not np.array_equal(recording.frames[1], recording.frames[2])  # intermediate frames differ


def test_cartpole_renders_each_step_at_50_frames_a_second() -> None:
    recording = record_episode(lambda obs: 0, "advgym/CartPole-v0", [0.0, 0.0, 0.05, 0.0], seed=0)
    assert recording.outcome.failure  # always pushing left topples the pole
    assert recording.frames_per_sec == 50.0  # CartPole's tau: 0.02 s a step
    assert len(recording.frames) == 1 + recording.outcome.length
    assert not_blank(recording.frames[-1])


def body_centre(frame: np.ndarray) -> tuple[float, float]:
    """Where the humanoid (its orange-brown body) is in the frame, as fractions of width and height."""
    f = frame.astype(int)
    r, g, b = f[..., 0], f[..., 1], f[..., 2]
    ys, xs = np.nonzero((r > 90) & (r - b > 50) & (r - g > 20))
    assert len(xs) > 100, "no humanoid in the frame"
    return float(xs.mean() / frame.shape[1]), float(ys.mean() / frame.shape[0])


def test_the_humanoid_camera_follows_the_body() -> None:
    env = gym.make("advgym/HumanoidStand-v0", render_mode="rgb_array")
    try:
        env.reset(seed=0)
        centred = body_centre(np.asarray(env.render()))
        mujoco_env = env.unwrapped
        qpos, qvel = mujoco_env.data.qpos.copy(), mujoco_env.data.qvel.copy()  # type: ignore[attr-defined]
        qpos[:2] += (3.0, 2.0)  # 3 m along, 2 m across: out of a fixed camera's view
        mujoco_env.set_state(qpos, qvel)  # type: ignore[attr-defined]
        moved = body_centre(np.asarray(env.render()))
    finally:
        env.close()
    assert abs(centred[0] - 0.5) < 0.1
    assert abs(moved[0] - 0.5) < 0.1 and abs(moved[1] - centred[1]) < 0.1


def test_a_humanoid_fall_stays_in_the_frame(tmp_path: Path) -> None:
    env = gym.make("advgym/HumanoidStand-v0")
    names = list(env.get_wrapper_attr("initial_condition_names"))
    env.close()
    x = np.zeros(len(names))
    x[names.index("qvel:root_vx")] = 0.1
    zero = lambda obs: np.zeros(17, dtype=np.float32)  # noqa: E731
    recording = record_episode(zero, "advgym/HumanoidStand-v0", x, seed=0, max_fps=1 / MIN_GIF_FRAME_S)
    assert recording.outcome.failure  # no control: it falls, in ≈ 40 steps
    # 15 ms a step: every other frame is drawn (a GIF shows at most 50 a second), and the last, the fall.
    assert recording.simulation_rate == pytest.approx(1 / 0.015)
    assert recording.frames_per_sec == pytest.approx(1 / 0.030)
    assert recording.simulation_frames == 1 + recording.outcome.length
    drawn = list(range(0, recording.simulation_frames, 2))
    assert len(recording.frames) == len(drawn) + (drawn[-1] != recording.simulation_frames - 1)
    assert recording.frames[0].shape == (240, 320, 3)
    for frame in (recording.frames[0], recording.frames[-1]):
        assert abs(body_centre(frame)[0] - 0.5) < 0.15
    # The GIF's one palette keeps the body's colour (a palette by pixel counts turns it grey).
    gif = write_video(tmp_path / "fall.gif", recording.frames, recording.frames_per_sec)
    with Image.open(gif) as im:
        im.seek(im.n_frames - 1)
        assert abs(body_centre(np.asarray(im.convert("RGB")))[0] - 0.5) < 0.15


def test_an_env_that_cannot_render_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="cannot render rgb_array frames"):
        record_episode(lambda obs: np.zeros(2, dtype=np.float32), "advgym/Synthetic-v0", [0.0, 0.0], seed=0)
