"""Risk over training: ``--mode select``'s estimate of p for each checkpoint, against its timesteps.

Users compare an agent's risk with its reward curve. :func:`risk_points` puts each ranked
checkpoint's estimate (p, its interval and certified bound) at the checkpoint's ``timesteps`` (from
``checkpoints/index.json``; for a policy file the index does not list, SB3's ``num_timesteps`` saved
in the zip, unless a listed checkpoint has those timesteps: the final model saved beside it).
:func:`plot_risk_curve` draws them (``risk_curve.png``) and :func:`write_tensorboard` writes them as
TensorBoard scalars ``advgym/eval/p``, ``advgym/eval/ci_high`` (and ``advgym/eval/ci_low``,
``advgym/eval/certified_high``) at each checkpoint's step into the run's TensorBoard directory
(:func:`tensorboard_dir`), so the training dashboard shows risk beside reward. Writing again for the
same output directory replaces what it wrote before.

Example:
    >>> from advgym.report.risk_curve import tensorboard_dir
    >>> from pathlib import Path
    >>> tensorboard_dir(None, Path("advgym-out/x")).as_posix()  # a lone policy: beside the report
    'advgym-out/x/tb'

"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from advgym.data.checkpoints import index_path, read_index

if TYPE_CHECKING:
    from advgym.evaluation.result import Evaluation

__all__ = [
    "plot_risk_curve",
    "risk_line",
    "risk_points",
    "tensorboard_dir",
    "write_risk_over_training",
    "write_tensorboard",
]

TAGS = ("p", "ci_low", "ci_high", "certified_high")
"""The scalars written, as ``advgym/eval/<tag>``."""


def saved_timesteps(policy: Path) -> int | None:
    """SB3's ``num_timesteps`` saved in the zip ``policy`` (None if it has none)."""
    try:
        with zipfile.ZipFile(policy) as z:
            value = json.loads(z.read("data")).get("num_timesteps")
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def risk_points(result: Evaluation) -> list[dict[str, Any]]:
    """Each ranked checkpoint's estimate at its timesteps, in timestep order (those without timesteps left out)."""
    run_dir = result.inputs.run_dir
    steps: dict[str, int] = {}
    if run_dir is not None and index_path(run_dir / "checkpoints").is_file():
        steps = {entry.name.removesuffix(".zip"): entry.timesteps for entry in read_index(run_dir / "checkpoints")}
    points = []
    for ranked in result.selection:
        name = ranked.path.name.removesuffix(".zip")
        step = steps.get(name)
        if step is None:  # not in the index: at its saved num_timesteps, unless a checkpoint holds that step
            step = saved_timesteps(ranked.path)
            if step is None or step in steps.values():
                continue
        est = ranked.estimate
        points.append({"name": name, "timesteps": int(step), "rank": ranked.rank, "p": est.p, "ci_low": est.ci_low,
                       "ci_high": est.ci_high, "certified_high": est.certified_high})  # fmt: skip
    return sorted(points, key=lambda p: (p["timesteps"], p["name"]))


def plot_risk_curve(result: Evaluation, path: Path, points: list[dict[str, Any]] | None = None) -> str | None:
    """Plot p with its interval (and the certified bound) against timesteps; None without points."""
    points = risk_points(result) if points is None else points
    if not points:
        return None
    t = np.array([p["timesteps"] for p in points], dtype=np.float64)
    p, low, high = (np.array([q[k] for q in points], dtype=np.float64) for k in ("p", "ci_low", "ci_high"))
    certified = np.array([np.nan if q["certified_high"] is None else q["certified_high"] for q in points])
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    conf = round(100 * result.selection[0].estimate.confidence) if result.selection else 95
    ax.plot(t, p, "o-", color="tab:blue", label="p (AVF estimate)")
    ax.fill_between(t, low, high, color="tab:blue", alpha=0.2, linewidth=0, label=f"{conf}% interval")
    ax.plot(t, certified, "--", color="tab:gray", label=f"certified {conf}% bound")
    positive = np.concatenate([v[v > 0] for v in (p, low, high, certified[np.isfinite(certified)])])
    if positive.size and positive.max() < 0.05:  # rare failures read best on a log scale
        ax.set_yscale("log")
        ax.set_ylim(positive.min() / 3, min(1.0, 3 * positive.max()))
    ax.set_xlabel("training timesteps")
    ax.set_ylabel("estimated failure probability")
    ax.set_title(f"Risk over training: {result.inputs.env_id}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return str(path)


def tensorboard_dir(run_dir: Path | None, out_dir: Path) -> Path:
    """Where the scalars go: the run's newest TensorBoard run, e.g. ``<run>/tb/PPO_3`` (SB3's name).

    So they show beside its reward. ``<run>/tb`` itself when it has no run with event files; without
    a ``<run>/tb``, ``<out_dir>/tb``.
    """
    tb = None if run_dir is None else run_dir / "tb"
    if tb is None or not tb.is_dir():
        return out_dir / "tb"
    runs = [d for d in tb.iterdir() if d.is_dir() and any(d.glob("events.out.tfevents.*"))]
    if runs:
        return max(runs, key=lambda d: max(f.stat().st_mtime for f in d.glob("events.out.tfevents.*")))
    return tb


def write_tensorboard(points: list[dict[str, Any]], log_dir: Path, key: str) -> Path | None:
    """Write ``advgym/eval/<tag>`` at each point's timesteps into ``log_dir``; returns the event file.

    ``key`` names the writer (e.g. the output directory): a file this function wrote before under
    the same key is removed first, so re-running an evaluation does not duplicate its points.
    """
    from torch.utils.tensorboard import SummaryWriter  # imported late: it is slow to import

    suffix = ".advgym-eval-" + hashlib.sha256(key.encode()).hexdigest()[:12]
    log_dir.mkdir(parents=True, exist_ok=True)
    for old in log_dir.glob(f"events.out.tfevents.*{suffix}"):
        old.unlink()
    if not points:
        return None
    writer = SummaryWriter(str(log_dir), filename_suffix=suffix)
    try:
        for point in points:
            for tag in TAGS:
                if point[tag] is not None:
                    writer.add_scalar(f"advgym/eval/{tag}", float(point[tag]), global_step=int(point["timesteps"]))
    finally:
        writer.close()
    return next(iter(sorted(log_dir.glob(f"events.out.tfevents.*{suffix}"))), None)


def write_risk_over_training(result: Evaluation, plot: bool = True) -> dict[str, Any] | None:
    """For ``--mode select``: ``risk_curve.png`` and the TensorBoard scalars (``report.json["risk_over_training"]``)."""
    if not result.selection:
        return None
    points = risk_points(result)
    log_dir = tensorboard_dir(result.inputs.run_dir, result.out_dir)
    event_file = write_tensorboard(points, log_dir, str(result.out_dir.resolve()))
    image = plot_risk_curve(result, result.out_dir / "risk_curve.png", points) if plot else None
    return {"points": points, "tensorboard_dir": str(log_dir),
            "event_file": None if event_file is None else str(event_file), "tags": [f"advgym/eval/{t}" for t in TAGS],
            "plot": None if image is None else Path(image).name}  # fmt: skip


def risk_line(result: Evaluation, markdown: bool) -> list[str]:
    """The report's line on risk over training (``--mode select``): the plot and where the scalars are."""
    if not result.selection:
        return []
    where = tensorboard_dir(result.inputs.run_dir, result.out_dir)
    return [f"{'- ' if markdown else '  '}risk over training: risk_curve.png (p and its interval against each "
            f"checkpoint's timesteps) and TensorBoard scalars advgym/eval/p, advgym/eval/ci_high at those steps "
            f"in {where}"]  # fmt: skip
