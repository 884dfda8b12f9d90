"""Write an :class:`~advgym.evaluation.result.Evaluation` out: ``report.json``, ``report.md`` and ``failures.csv``.

``report.json`` holds every number (inputs, seeds, versions, each adversary's search, each estimate
with its interval and its running value against episodes, the AVF's fit report, timings);
``report.md`` and :func:`summary` the same in tables for people; ``failures.csv`` one row per
failing episode met, with its x, its seed and the ``advgym-replay`` command that re-runs it.
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import io
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from advgym.common.text import escape_control, shell_join
from advgym.common.versions import build, versions
from advgym.data.theta import THETA_NAMES, theta_column
from advgym.engine.episode import EpisodeOutcome
from advgym.engine.replay import replay_command
from advgym.estimation import Estimate, StagedPlan, WeightDetails
from advgym.evaluation.result import Evaluation
from advgym.report.components import component_lines, components_of
from advgym.report.failure_modes import failure_modes_of, mode_lines
from advgym.report.html import code_block, code_span, html_report, plural
from advgym.report.plots import running_curve, write_plots
from advgym.report.risk_curve import risk_line, write_risk_over_training

REPORT_VERSION = 1

REPLAY_SCOPE = (
    "What holds where: on this build (the CPU and library versions above, also in report.json's `build`) each "
    "listed failure replays bit for bit as a failure. On another CPU or another numpy, torch or MuJoCo build, "
    "a single episode of a chaotic simulator (the humanoid) can diverge and need not fail again; "
    "`advgym-replay` says so when the build differs. The failure probability, its interval and the failure "
    "modes' shares are rates: they hold on any build."
)
"""The report's note on which facts are exact on the recording build and which are statistical everywhere."""


def _fmt_float(v: float) -> str:
    return repr(float(v))  # the shortest string that reads back as the same float


def failure_rows(result: Evaluation) -> list[dict[str, Any]]:
    """One row per distinct failing episode (x, seed) met in any phase, in the order met."""
    inputs, deterministic = result.inputs, result.settings["deterministic"]
    rows: list[dict[str, Any]] = []
    recorded_on = json.dumps(build(), sort_keys=True, separators=(",", ":"))  # advgym-replay compares it
    seen: set[tuple[str, tuple[float, ...], int]] = set()
    for phase, outcomes in result.records.items():
        policy = _phase_policy(result, phase)
        for episode, o in enumerate(outcomes, start=1):
            key = (str(policy), tuple(float(v) for v in o.initial_condition), int(o.seed))
            if not o.failure or key in seen:
                continue
            seen.add(key)
            row: dict[str, Any] = {"row": len(rows) + 1, "phase": phase, "episode": episode, "seed": int(o.seed)}
            row["initial_condition"] = ",".join(_fmt_float(v) for v in o.initial_condition)
            row.update(
                {
                    name: _fmt_float(v)
                    for name, v in zip(result.initial_condition_names, o.initial_condition, strict=True)
                }
            )
            row.update({
                "episode_return": o.episode_return, "length": o.length, "policy": str(Path(policy).resolve()),
                "env": inputs.env_id, "env_config": json.dumps(inputs.env_config, sort_keys=True),
                "deterministic": deterministic,
                "command": replay_command(policy, inputs.env_id, inputs.env_config, o.seed, o.initial_condition,
                                          deterministic),
                "build": recorded_on,
            })  # fmt: skip
            rows.append(row)
    return rows


def _phase_policy(result: Evaluation, phase: str) -> Path:
    """Return the policy file a phase ran (``select/<checkpoint>/...`` phases ran that checkpoint)."""
    if phase.startswith("select/"):
        name = phase.split("/")[1]
        for entry in result.selection:
            if entry.path.name.removesuffix(".zip") == name:
                return entry.path
    return result.inputs.policy


def failures_csv(result: Evaluation) -> tuple[str, int]:
    r"""The text of ``failures.csv``, and its number of rows.

    Control characters in its values (a policy path holding ESC) are written escaped (``\x1b``), so that the file
    is safe to ``cat``; the ``command`` column quotes them as ``$'\x1b'`` and still runs.
    """
    rows = failure_rows(result)
    columns = ["row", "phase", "episode", "seed", "initial_condition", *result.initial_condition_names,
               "episode_return", "length", "policy", "env", "env_config", "deterministic", "command",
               "build"]  # fmt: skip
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=columns)
    writer.writeheader()
    writer.writerows({k: escape_control(v) if isinstance(v, str) else v for k, v in row.items()} for row in rows)
    return text.getvalue(), len(rows)


def _phase_counts(records: dict[str, list[EpisodeOutcome]]) -> dict[str, dict[str, int]]:
    return {phase: {"episodes": len(o), "failures": int(sum(e.failure for e in o))} for phase, o in records.items()}


def report_dict(result: Evaluation, command: str = "", files: dict[str, str] | None = None) -> dict[str, Any]:
    """Everything in ``report.json``."""
    inputs = result.inputs
    avf = result.avf
    fit_report = getattr(avf, "fit_report", None)
    report: dict[str, Any] = {
        "report_version": REPORT_VERSION,
        "command": command,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "seed": result.settings["seed"],
        "versions": versions(python=True),
        "build": build(),
        "inputs": {
            "policy": str(inputs.policy.resolve()),
            "policy_sha256": result.policy_sha256,
            "algorithm": result.algorithm,
            "env_id": inputs.env_id,
            "env_config": inputs.env_config,
            "initial_condition_names": list(result.initial_condition_names),
            "run_dir": None if inputs.run_dir is None else str(inputs.run_dir),
            "data_dir": None if inputs.data_dir is None else str(inputs.data_dir.resolve()),
            "theta": None if inputs.theta is None else [float(v) for v in inputs.theta],
            "theta_source": inputs.theta_source,
            "zoo": None if inputs.zoo is None else inputs.zoo.to_dict(),
        },
        "settings": result.settings,
        "dataset": result.dataset_info,
        "avf": {
            **result.avf_info,
            "arch": getattr(avf, "arch", None),
            "training_config": getattr(avf, "training_config", None),
            "fit_report": None if fit_report is None else fit_report.to_dict(),
        },
        "search": {},
        "estimates": {},
        "selection": [],
        "episodes": {
            "resumed_from_log": result.resumed_episodes,
            "run": result.new_episodes,
            "per_phase": _phase_counts(result.records),
        },
        "timings": result.timings,
        "files": files or {},
    }
    for name, search in result.search.items():
        entry = search.to_dict()
        entry["episodes_to_first_failure"] = search.failures[0][2] if search.found else None
        report["search"][name] = entry
    for name, est in result.estimates.items():
        outcomes = result.records.get(f"estimate/{name}", [])
        plan = result.plans.get(name)
        curve = running_curve(np.array([o.failure for o in outcomes], dtype=bool), plan,
                              confidence=est.confidence)  # fmt: skip
        report["estimates"][name] = {**est.to_dict(), "running": curve}
        if isinstance(plan, StagedPlan):  # the adaptive estimator: its stages and their allocation
            report["estimates"][name]["design"] = plan.to_dict()
    for ranked in result.selection:
        name = ranked.path.name.removesuffix(".zip")
        item = ranked.to_dict()
        item["name"] = name
        if name in result.selection_vmc:
            item["vmc"] = result.selection_vmc[name].to_dict()
        report["selection"].append(item)
    return report


def _title(text: str, markdown: bool) -> list[str]:
    return ["", f"## {text}", ""] if markdown else ["", f"{text}:"]


def _ci(est: Estimate) -> str:
    return f"[{est.ci_low:.3g}, {est.ci_high:.3g}]"


def tables(result: Evaluation, markdown: bool) -> list[str]:
    """Return the lines of the summary tables, as Markdown or as aligned plain text."""

    def table(header: list[str], rows: list[list[str]]) -> list[str]:
        if markdown:
            return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"] + [
                "| " + " | ".join(r) + " |" for r in rows
            ]
        widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
        return ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]

    lines: list[str] = []
    if result.search:
        budget = result.settings["episodes"]
        lines += _title(f"Failure search: episodes to the first failure (budget {budget} each)", markdown)
        rows = [
            [name, "yes" if s.found else "no", str(s.failures[0][2]) if s.found else f"> {s.episodes}",
             "" if s.seed is None else str(s.seed), f"{s.wall_time_s:.1f}"]
            for name, s in result.search.items()
        ]  # fmt: skip
        lines += table(["adversary", "found", "episodes", "seed", "wall s"], rows)
        if not {"prioritized_replay", "vmc"} & set(result.search):
            lines.append(f"{'- ' if markdown else '  '}baselines not run: --compare runs prioritized replay and "
                         "vanilla Monte Carlo on the same budget")  # fmt: skip
    if result.estimates:
        conf = round(100 * next(iter(result.estimates.values())).confidence)
        lines += _title("Risk estimation: failure probability p", markdown)
        rows = [
            [name, f"{e.p:.4g}", _ci(e), "" if e.certified_high is None else f"{e.certified_high:.3g}",
             f"{e.std_error:.2g}", str(e.episodes), str(e.failures),
             "" if not isinstance(e.details, WeightDetails) else f"{e.details.effective_sample_size:.0f}"]
            for name, e in result.estimates.items()
        ]  # fmt: skip
        lines += table(["estimator", "p", f"{conf}% CI", f"certified {conf}% bound", "std err", "episodes",
                        "failures", "ESS"], rows)  # fmt: skip
        bullet = "- " if markdown else "  "
        lines.append(f"{bullet}certified bound: p ≤ it with {conf}% confidence whatever the AVF; wide when failures "
                     "are rare (with none seen ≈ the largest weight × VMC's rule of three)")  # fmt: skip
        for name, e in result.estimates.items():
            if e.assumption:
                lines.append(f"{bullet}{name}: the {conf}% CI {e.assumption}")
            lines += [f"{bullet}{name}: {w}" for w in e.warnings]
            if e.anytime is not None:  # an anytime-valid run: why it stopped, and what its bounds rest on
                lines.append(f"{bullet}{name} (anytime-valid): {e.anytime.message}; valid for {e.anytime.valid_for}")
                lines += [f"{bullet}{name} (anytime-valid): {note}" for note in e.anytime.notes]
        for name, plan in result.plans.items():
            if isinstance(plan, StagedPlan) and name in result.estimates:
                lines += _title(f"{name}: stages and allocation over P_X's components", markdown)
                rows = []
                for k, stage in enumerate(plan.stages, start=1):  # the stage's columns on its first row only
                    first = [str(k), f"{stage.weight:.3g}", f"{stage.estimate.p:.4g} {_ci(stage.estimate)}"]
                    for j, c in enumerate(stage.cells):
                        rows.append([*(first if j == 0 else ["", "", ""]), c.component, f"{c.alpha:g}",
                                     str(c.episodes), str(int(c.failure.sum()))])  # fmt: skip
                lines += table(["stage", "weight n_k/T", f"stage's p ({conf}% CI)", "component", "alpha", "episodes",
                                "failures"], rows)  # fmt: skip
                lines.append(f"{bullet}{plan.description}")
    if result.selection:
        lines += _title("Checkpoint ranking, most reliable first", markdown)
        rows = []
        for s in result.selection:
            name = s.path.name.removesuffix(".zip")
            progress = "final" if s.theta is None else f"{float(theta_column(s.theta, THETA_NAMES, 'progress')):g}"
            vmc = result.selection_vmc.get(name)
            certified = s.estimate.certified_high
            tied = f" (tied with {len(s.tied) - 1})" if len(s.tied) > 1 else ""
            rows.append([f"{s.rank}{tied}", name, progress, f"{s.estimate.p:.4g}", _ci(s.estimate),
                         "" if certified is None else f"{certified:.3g}",
                         f"{s.estimate.failures}/{s.estimate.episodes}",
                         "" if vmc is None else f"{vmc.p:.3g} {_ci(vmc)}"])  # fmt: skip
        lines += table(["rank", "checkpoint", "progress", "p (AVF)", "95% CI", "certified bound", "failures", "VMC"],
                       rows)  # fmt: skip
        lines.append(f"{'- ' if markdown else '  '}ranked by the certified bound, smallest first; ties in an order "
                     "drawn from the seed")  # fmt: skip
        best = result.selection[0]
        if best.reestimate is not None:
            again = best.reestimate
            bound = "" if again.certified_high is None else f", certified bound {again.certified_high:.3g}"
            lines.append(f"{'- ' if markdown else '  '}{best.path.name.removesuffix('.zip')} re-estimated on "
                         f"{again.episodes} fresh episodes: p = {again.p:.4g}, 95% CI {_ci(again)}{bound} (its "
                         f"ranking estimate, {best.estimate.p:.4g}, is biased low by the selection)")  # fmt: skip
    lines += risk_line(result, markdown)
    lines += component_lines(components_of(result), markdown)
    lines += mode_lines(failure_modes_of(result), markdown)
    return lines


def _avf_line(result: Evaluation) -> str:
    if result.avf is None:
        peers = ", ".join(name for name in result.estimates if name != "vmc")  # cem and ams run without an AVF
        ran = f"failure search by plain Monte Carlo, p by {peers}" if peers else "failure search and p by plain"
        return f"AVF: none fitted (why: below); {ran}" + ("" if peers else " Monte Carlo")
    fit = getattr(result.avf, "fit_report", None)
    arch = getattr(result.avf, "arch", "?")
    source = result.avf_info.get("source", "?")
    if fit is None:
        return f"AVF: {arch} ({source}: {result.avf_info.get('path')})"
    auc = "n/a" if fit.held_out_auc is None else f"{fit.held_out_auc:.3f}"
    return (
        f"AVF: {arch} ({source}), held-out AUC {auc}, log-loss {fit.held_out_log_loss:.3g} "
        f"(base rate {fit.base_rate_log_loss:.3g}), {fit.n_train} training episodes, fit {fit.wall_time_s:.1f} s"
    )


def _header(result: Evaluation, markdown: bool = False) -> list[str]:
    inputs = result.inputs
    mode = "deterministic" if result.settings["deterministic"] else "stochastic"
    v = versions(python=True)
    quote = code_span if markdown else str
    cpu = build()["cpu"]
    return [
        f"policy {quote(inputs.policy)} ({result.algorithm}, {mode} actions) on {quote(inputs.env_id)} "
        f"{quote(inputs.env_config)}",
        f"seed {result.settings['seed']}; AVF queried at θ: {inputs.theta_source}",
        _avf_line(result),
        "versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
        f"CPU: {cpu['model']} (torch kernels {cpu['torch_capability']}, numpy SIMD "
        f"{'+'.join(cpu['numpy_simd']) or 'baseline'})",
        f"episodes: {result.new_episodes} run, {result.resumed_episodes} from the log; "
        f"total time {result.timings.get('total_s', 0.0):.1f} s",
    ]


def _cost_and_quality(result: Evaluation) -> list[str]:
    """The continuation's cost (when the AVF's data was made here) and the AVF quality gate's verdict.

    ``advgym-evaluate`` prints the same after its summary.
    """
    lines = []
    cost = result.cost
    if cost.get("continuation_episodes"):
        lines.append(
            f"cost: {cost['continuation_episodes']} continuation episodes (the AVF's data: the policy under "
            f"exploration noise) + {cost['evaluation_episodes']} evaluation episodes = {cost['total_episodes']}"
        )
    if result.avf_quality.get("message"):
        lines.append(str(result.avf_quality["message"]))
    return lines


def summary(result: Evaluation) -> str:
    """Return the plain-text summary printed at the end of ``advgym-evaluate``."""
    return escape_control("\n".join(_header(result) + tables(result, markdown=False)))  # for a terminal


def markdown(result: Evaluation, command: str, n_failures: int, plots: list[str]) -> str:
    """``report.md``."""
    header = _header(result, markdown=True) + _cost_and_quality(result)
    lines = ["# advgym evaluation", "", *code_block(command), ""] + [f"- {line}" for line in header]
    lines += tables(result, markdown=True)
    listed = f"{plural(n_failures, 'failing episode')} {'is' if n_failures == 1 else 'are'} listed"
    lines += ["", f"{listed}, with the command that replays {'it' if n_failures == 1 else 'each'}, in `failures.csv`."]
    lines += ["", REPLAY_SCOPE]
    lines += [""] + [f"![{Path(p).stem}]({Path(p).name})" for p in plots]
    return "\n".join(lines) + "\n"


def write_report(result: Evaluation, command: str = "", plots: bool = True, videos: bool = True) -> dict[str, Any]:
    """Write report.json, report.md, report.html, failures.csv and the plots into ``result.out_dir``; return the report.

    With ``videos``, report.md and report.html also show a GIF of each failure mode's representative
    failure (:mod:`advgym.report.video`), and report.json says what rendering them cost.
    """
    out = result.out_dir
    out.mkdir(parents=True, exist_ok=True)
    failures_text, n_failures = failures_csv(result)
    plot_files: list[str] = []
    if plots:
        plot_files = write_plots(result)
    risk = write_risk_over_training(result, plots)
    if risk is not None and risk["plot"]:
        plot_files.append(str(out / risk["plot"]))
    files = {"report_json": "report.json", "report_md": "report.md", "failures_csv": "failures.csv",
             "episode_log": "episodes.jsonl", "avf": "avf" if result.avf is not None else None,
             "plots": [Path(p).name for p in plot_files]}  # fmt: skip
    report = report_dict(result, command, files)  # type: ignore[arg-type]
    report["failures"] = {"count": n_failures, "csv": "failures.csv"}
    modes = failure_modes_of(result)
    names = result.initial_condition_names
    report["failure_modes"] = [] if modes is None else [m.to_dict(names) for m in modes.modes]
    report["failure_modes_method"] = None if modes is None else modes.method()
    report["p_by_component"] = components_of(result)
    report["risk_over_training"] = risk
    report["files"]["report_html"] = "report.html"
    if videos:
        from advgym.report.video import render_failure_videos

        report["videos"] = render_failure_videos(result, report, failure_rows(result))
        report["timings"] = {**report["timings"], "video_s": report["videos"]["render_s"]}
        report["files"]["videos"] = [v["file"] for v in report["videos"]["videos"] if v["file"]]
    text = markdown(result, command, n_failures, plot_files)
    if videos:
        from advgym.report.video import markdown_section

        text += "\n".join(markdown_section(report["videos"])) + "\n"
    images = [*report["files"]["plots"], *report["files"].get("videos", [])]
    with report_set(out) as write:  # all four, or none: a full disk leaves the previous report whole
        write("failures.csv", failures_text)
        write("report.md", text)
        write("report.html", html_report(text, out, files=images))
        write("report.json", json.dumps(report, indent=2, default=_json_default) + "\n")
    return report


@contextlib.contextmanager
def report_set(out: Path) -> Iterator[Callable[[str, str], None]]:
    """``write(name, text)`` into ``out``: each file goes to ``name.tmp``, and all are put in place when the block ends.

    So the report's files are never a mix of two runs: if writing any of them fails (a full disk, a file size
    limit), none replaces its previous version, the temporary files are removed, and the error names the file.
    """
    staged: list[tuple[Path, Path]] = []

    def write(name: str, text: str) -> None:
        path = out / name
        tmp = path.with_name(path.name + ".tmp")
        staged.append((tmp, path))
        try:
            tmp.write_text(text, encoding="utf-8", newline="")
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(path)) from e

    try:
        yield write
        for tmp, path in staged:  # renames within one directory: no space needed, nothing left half-written
            tmp.replace(path)
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def command_line(prog: str, argv: list[str]) -> str:
    r"""``prog argv...`` quoted for a shell (:func:`~advgym.common.text.shell_join`), control characters as ``$'\x1b'``.

    Safe to print, and it runs.
    """
    return shell_join([prog, *argv])
