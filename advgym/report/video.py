"""Watch it fail: an animated GIF of each failure mode's representative failure, for the report.

:func:`render_failure_videos` replays off-screen the failures a report points to, each failure
mode's representative (``report.json``'s ``failure_modes``) or, in a report without modes, the
first :data:`FALLBACK_FAILURES` rows of ``failures.csv``, and writes each as a GIF into
``<out>/videos/`` that plays in real time at the simulation's rate
(:func:`advgym.engine.replay.record_episode`, :func:`advgym.engine.replay.write_video`): every highway-env
simulation frame, not one per policy step, and the humanoid through a camera that follows it.
``report.md`` and ``report.html`` show them; ``advgym-evaluate --no-video`` skips them.

A failure that cannot be rendered (an env without ``rgb_array`` rendering, no OpenGL) gets its
reason in the report and a warning; the evaluation's numbers are written all the same.

Example:
    >>> from advgym.report.video import render_failure_videos  # doctest: +SKIP
    >>> videos = render_failure_videos(result, report, failure_rows(result))  # doctest: +SKIP
    >>> videos["render_s"], [v["file"] for v in videos["videos"]]  # doctest: +SKIP
    (4.2, ['videos/mode-1.gif', 'videos/mode-2.gif'])

"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from advgym.data.zoo import build_policy_for
from advgym.engine.replay import MIN_CLIP_S, MIN_GIF_FRAME_S, gif_schedule, record_episode, slow_motion, write_video
from advgym.evaluation.result import Evaluation
from advgym.report.html import code_block, code_span, plural

VIDEO_DIR = "videos"
"""Where the GIFs go, inside the output directory."""
FALLBACK_FAILURES = 3
"""Without failure modes in the report: how many of ``failures.csv``'s first rows get a GIF."""
MAX_WIDTH = 600
"""Frames wider than this [px] are scaled down (highway-env and CartPole render 600 px wide, the humanoid 320)."""


@dataclass(frozen=True)
class FailureToWatch:
    """One failure to render: which episode, and what the report calls it."""

    name: str
    """File stem, e.g. ``mode-1``."""
    label: str
    """Caption, e.g. ``mode 1 (cut_in)``."""
    policy: Path
    initial_condition: list[float]
    seed: int
    command: str
    """The ``advgym-replay`` command that re-runs it."""
    description: str = ""
    """What sets its mode apart (the mode's ``description``), if it has one."""


@dataclass
class FailureVideo:
    """A rendered failure: its GIF, what it shows and what it cost."""

    name: str
    label: str
    seed: int
    command: str
    description: str
    file: str | None
    """The GIF, relative to the output directory (None: not rendered, see :attr:`error`)."""
    failed_again: bool | None = None
    """Whether the replay failed, as recorded (it always should)."""
    length: int | None = None
    """Policy steps of the replayed episode."""
    simulation_frames: int | None = None
    """Frames rendered: the reset's and every simulation frame after it."""
    frames_per_sec: float | None = None
    """Simulated frames per second."""
    gif_frames: int | None = None
    """Frames in the GIF: faster simulations thinned to ≤ 50 a second (:func:`advgym.engine.replay.frame_stride`)."""
    seconds: float | None = None
    """Simulated time the GIF shows [s]."""
    bytes: int | None = None
    slow_motion: float = 1.0
    """How much slower than real time the GIF plays (> 1 for a failure over in under 3 s, to see it coming)."""
    render_s: float = 0.0
    """Wall-clock time to replay, render and encode it [s]."""
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def failures_to_watch(
    result: Evaluation, report: dict[str, Any], failure_rows: list[dict[str, Any]]
) -> tuple[str, list[FailureToWatch]]:
    """Which failures get a GIF: each failure mode's representative, else the first of ``failure_rows``.

    ``report`` is ``report.json``'s content (its ``failure_modes``), ``failure_rows`` the rows of
    ``failures.csv`` (:func:`advgym.report.writer.failure_rows`). Returns the source (``"failure_modes"`` or
    ``"failures.csv"``) and the failures.
    """
    inputs = result.inputs
    names = list(result.initial_condition_names)
    modes = report.get("failure_modes") or []
    if modes:
        watch = []
        for i, mode in enumerate(modes, start=1):
            representative = mode["representative"]
            by_name = representative["initial_condition"]
            x = [float(by_name[n]) for n in names] if isinstance(by_name, dict) else [float(v) for v in by_name]
            seed = int(representative["seed"])
            command = str(representative["replay"])
            policy = Path(representative.get("policy") or inputs.policy)
            share = mode.get("share_of_p")
            failures = mode.get("failures")
            label = (
                f"mode {i}: "
                + (plural(int(failures), "failure") if failures is not None else "? failures")
                + ("" if share is None else f", {100 * float(share):.0f}% of p")
            )
            component, component_share = mode.get("component"), mode.get("component_share")
            if component not in (None, "P_X") and component_share is not None:
                mixed = "" if float(component_share) >= 1.0 else f" (it mixes: {100 * float(component_share):.0f}%)"
                label += f"; shown: a failure from {component}{mixed}"
            watch.append(FailureToWatch(f"mode-{i}", label, policy, x, seed, command,
                                        str(mode.get("description") or "")))  # fmt: skip
        return "failure_modes", watch
    rows = failure_rows[:FALLBACK_FAILURES]
    watch = [
        FailureToWatch(
            f"failure-{row['row']}", f"failure {row['row']} ({row['phase']}, episode {row['episode']})",
            Path(row["policy"]), [float(v) for v in row["initial_condition"].split(",")], int(row["seed"]),
            row["command"],
        )
        for row in rows
    ]  # fmt: skip
    return "failures.csv", watch


def render_failure_videos(
    result: Evaluation, report: dict[str, Any], failure_rows: list[dict[str, Any]]
) -> dict[str, Any]:
    """Render a GIF of each failure :func:`failures_to_watch` picks into ``<out>/videos/``; what ``report.json`` keeps.

    Returns ``{"source", "videos": [FailureVideo.to_dict()...], "render_s"}``, ``render_s`` the total
    wall-clock time.
    """
    inputs = result.inputs
    source, watch = failures_to_watch(result, report, failure_rows)
    started = time.perf_counter()
    videos = [_render(result, item) for item in watch]
    return {"source": source, "videos": [v.to_dict() for v in videos], "render_s": time.perf_counter() - started,
            "env_id": inputs.env_id}  # fmt: skip


def _render(result: Evaluation, item: FailureToWatch) -> FailureVideo:
    inputs = result.inputs
    video = FailureVideo(item.name, item.label, item.seed, item.command, item.description, None)
    started = time.perf_counter()
    relative = f"{VIDEO_DIR}/{item.name}.gif"
    try:
        deterministic, device = bool(result.settings["deterministic"]), str(result.settings.get("device", "cpu"))
        # Built as the evaluation built it (rl-zoo3's vecnormalize.pkl and all), so the failure shows as met.
        policy = build_policy_for(item.policy, inputs.env_id, inputs.env_config, deterministic=deterministic,
                                  device=device, source=inputs.env_source)  # fmt: skip
        recording = record_episode(policy, inputs.env_id, item.initial_condition, item.seed, inputs.env_config,
                                   deterministic, device, max_fps=1 / MIN_GIF_FRAME_S,
                                   source=inputs.env_source)  # fmt: skip
        path = write_video(result.out_dir / relative, recording.frames, recording.frames_per_sec, MAX_WIDTH)
    except Exception as e:  # no OpenGL, no renderer, ...: the report says why, and keeps its numbers
        video.error = " ".join(f"{type(e).__name__}: {e}".split())
        warnings.warn(f"no video of {item.label}: {video.error}", RuntimeWarning, stacklevel=2)
        video.render_s = time.perf_counter() - started
        return video
    keep, _ = gif_schedule(len(recording.frames), recording.frames_per_sec)
    video.file = relative
    video.failed_again = bool(recording.outcome.failure)
    video.length = int(recording.outcome.length)
    video.simulation_frames = recording.simulation_frames
    video.frames_per_sec = float(recording.simulation_rate)
    video.gif_frames = len(keep)
    video.seconds = (recording.simulation_frames - 1) / recording.simulation_rate
    video.bytes = path.stat().st_size
    video.slow_motion = slow_motion(len(recording.frames), recording.frames_per_sec)
    video.render_s = time.perf_counter() - started
    return video


def markdown_section(videos: dict[str, Any]) -> list[str]:
    """The "Watch it fail" section of ``report.md``: each GIF with what it shows and the command that replays it."""
    items = videos["videos"]
    where = "each failure mode's representative" if videos["source"] == "failure_modes" else (
        f"the first {len(items)} of failures.csv's failures (no failure modes in this report)")  # fmt: skip
    lines = ["", "## Watch it fail", ""]
    if not items:
        return [*lines, "No failure was found, so there is nothing to watch."]
    lines += [f"An animated GIF of {where}, replayed off-screen and shown at the simulation's rate, in real time "
              f"(a failure over in under {MIN_CLIP_S:g} s slowed down to last {MIN_CLIP_S:g} s); "
              f"rendered in {videos['render_s']:.1f} s (`--no-video` skips this)."]  # fmt: skip
    for v in items:
        lines += ["", f"### {v['label'].capitalize()}", ""]
        if v["description"]:
            lines += [v["description"], ""]
        if v["file"] is None:
            lines += [f"Not rendered: {code_span(v['error'])}", "", *_replay_block(v["command"])]
            continue
        again = "fails again, as recorded," if v["failed_again"] else "did NOT fail on replay, stopped"
        lines += [
            f"![{v['label']}]({v['file']})",
            "",
            f"seed {v['seed']}: {again} after {plural(v['length'], 'policy step')}; "
            f"{plural(v['simulation_frames'], 'simulation frame')} at {v['frames_per_sec']:.3g} per second "
            f"({v['seconds']:.2f} s simulated), {v['gif_frames']} in the GIF ({v['bytes'] / 1000:.0f} kB), rendered "
            f"in {v['render_s']:.1f} s."
            + (
                f" Shown {v['slow_motion']:.2g}× slower than real time: it is over in {v['seconds']:.2f} s."
                if v.get("slow_motion", 1.0) > 1.0
                else ""
            ),
            *_replay_block(v["command"]),
        ]
    return lines


def _replay_block(command: str) -> list[str]:
    """The replay command, folded away in a ``<details>`` block (it holds every coordinate of x)."""
    return ["", "<details>", "<summary>The command that replays it</summary>", "", *code_block(command), "",
            "</details>"]  # fmt: skip
