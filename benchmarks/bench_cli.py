"""What ``advgym-evaluate`` costs a user: ``--help``'s wall time, and the CartPole main job's and where it goes.

* ``--help``: the median (and range) wall time and CPU time of ``--runs`` fresh interpreter
  processes running ``advgym-evaluate --help`` (alternating with another checkout's with
  ``--baseline-repo``), and which heavy modules building the parser loaded (none should: it needs
  no torch, scipy, SB3 or evaluation code).
* The main job: ``advgym-evaluate --policy examples/agents/cartpole/model.zip`` with its defaults
  (plus ``--main-args``), on a fresh copy of the committed agent's run directory, so the AVF is
  fitted as on a user's first run; its wall time, and report.json's timings by phase (continuation
  data, setup, AVF fit, each adversary's search, each estimate, video, the rest: report writing and
  interpreter start).

Timings depend on the machine and its load: compare runs made on one machine, in alternation if it
is shared, and say so with the numbers.

    python benchmarks/bench_cli.py                              # both, printed
    python benchmarks/bench_cli.py --skip-main --runs 9         # --help only
    python benchmarks/bench_cli.py --skip-main --baseline-repo ../other-checkout  # --help, alternating
    python benchmarks/bench_cli.py --main-args=--compare --label compare --out benchmarks/results/bench_cli.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
AGENT = Path("examples/agents/cartpole")
HEAVY = ("torch", "scipy", "stable_baselines3", "sklearn", "matplotlib", "advgym.evaluation", "advgym.estimation")
"""Modules that building the parser must not import."""
CLI = "from advgym.cli import main; raise SystemExit(main())"


def _env(repo: Path) -> dict[str, str]:
    """The environment of a measured process: ``repo`` first on its path (it also runs in ``repo``)."""
    return {**os.environ, "PYTHONPATH": str(repo)}


def _run_help(repo: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds: user + system) of one fresh ``advgym-evaluate --help`` process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", CLI, "--help"], env=_env(repo), cwd=repo, capture_output=True, text=True
    )
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise RuntimeError(f"advgym-evaluate --help exited {done.returncode}: {done.stderr.strip()}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _summary(runs: list[tuple[float, float]], repo: Path) -> dict[str, Any]:
    wall, cpu = [w for w, _ in runs], [c for _, c in runs]
    probe = ("import sys; from advgym.cli import evaluate_parser; evaluate_parser(); "
             f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")  # fmt: skip
    loaded = subprocess.run(
        [sys.executable, "-c", probe], env=_env(repo), cwd=repo, capture_output=True, text=True, check=True
    )
    return {
        "repo": str(repo),
        "runs": len(runs),
        "median_s": statistics.median(wall),
        "min_s": min(wall),
        "max_s": max(wall),
        "seconds": wall,
        "median_cpu_s": statistics.median(cpu),
        "cpu_seconds": cpu,
        "heavy_modules_loaded": loaded.stdout.split(),
    }


def help_time(repo: Path, runs: int, baseline: Path | None = None) -> dict[str, Any]:
    """``runs`` fresh ``advgym-evaluate --help`` processes (alternating with ``baseline``'s, if given).

    Returns the wall and CPU seconds (median, range) and the heavy modules building the parser loaded,
    for ``repo`` and, under ``"baseline"``, for ``baseline``.
    """
    mine: list[tuple[float, float]] = []
    theirs: list[tuple[float, float]] = []
    for _ in range(runs):
        mine.append(_run_help(repo))
        if baseline is not None:
            theirs.append(_run_help(baseline))
    result = _summary(mine, repo)
    if baseline is not None:
        result["baseline"] = _summary(theirs, baseline)
    return result


def main_job(repo: Path, extra: list[str]) -> dict[str, Any]:
    """Run the CartPole main job on a fresh copy of the committed agent; its wall time and report.json's timings."""
    with tempfile.TemporaryDirectory(prefix="advgym-bench-cli-") as tmp:
        run = Path(tmp) / "cartpole"
        shutil.copytree(repo / AGENT, run, ignore=shutil.ignore_patterns("avf-cache"))
        out = Path(tmp) / "out"
        command = ["--policy", str(run / "model.zip"), "--out", str(out), "--no-progress", *extra]
        t = time.perf_counter()
        done = subprocess.run(
            [sys.executable, "-c", CLI, *command], env=_env(repo), cwd=repo, capture_output=True, text=True
        )
        wall = time.perf_counter() - t
        if done.returncode != 0:
            raise RuntimeError(f"the main job exited {done.returncode}: {done.stderr.strip()[-500:]}")
        report = json.loads((out / "report.json").read_text())
    timings = {k.removesuffix("_s"): float(v) for k, v in report["timings"].items()}
    total = timings.pop("total", wall)
    phases = dict(sorted(timings.items(), key=lambda kv: -kv[1]))
    phases["other (report, interpreter start)"] = wall - total - phases.get("video", 0.0)
    return {
        "command": "advgym-evaluate --policy " + shlex.join([str(AGENT / "model.zip"), *extra]),
        "wall_s": wall,
        "evaluation_s": total,
        "phases_s": phases,
        "episodes": report.get("cost", {}),
        "search": sorted(report.get("search", {})),
        "estimates": sorted(report.get("estimates", {})),
    }


def markdown(result: dict[str, Any]) -> str:
    h = result["help"]
    lines = [f"## {result['label']} ({result['date']}, {result['machine']})", ""]
    pairs = [("this checkout", h), ("baseline", h.get("baseline"))] if h else []
    for name, x in [(n, x) for n, x in pairs if x]:
        cpu = f", median {x['median_cpu_s']:.2f} s CPU" if "median_cpu_s" in x else ""
        lines.append(f"`advgym-evaluate --help` ({name}, {x.get('repo', result['repo'])}): median "
                     f"{x['median_s']:.2f} s wall over {x['runs']} processes (range {x['min_s']:.2f}-"
                     f"{x['max_s']:.2f} s){cpu}; heavy modules loaded by the parser: "
                     f"{', '.join(x['heavy_modules_loaded']) or 'none'}.")  # fmt: skip
    m = result["main"]
    if m:
        lines += ["", f"Main job `{m['command']}`: {m['wall_s']:.0f} s wall (one run); searches: "
                  f"{', '.join(m['search']) or 'none'}; estimates: {', '.join(m['estimates']) or 'none'}.", "",
                  "| phase | s | share |", "|---|---:|---:|"]  # fmt: skip
        lines += [f"| {k} | {v:.1f} | {100 * v / m['wall_s']:.0f} % |" for k, v in m["phases_s"].items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repo", type=Path, default=REPO, help="the advgym checkout to measure (default: this one)")
    parser.add_argument("--runs", type=int, default=5, help="--help processes (default: 5)")
    parser.add_argument("--baseline-repo", type=Path, help="another checkout whose --help runs alternate with these")
    parser.add_argument("--skip-help", action="store_true")
    parser.add_argument("--skip-main", action="store_true")
    parser.add_argument("--main-args", default="", help="extra advgym-evaluate options for the main job")
    parser.add_argument("--label", default="advgym-evaluate", help="heading of this measurement")
    parser.add_argument("--machine", default=f"{os.cpu_count()} cores", help="what to say about the machine")
    parser.add_argument("--out", type=Path, help="append the result to this JSON list (and print its Markdown)")
    args = parser.parse_args(argv)
    repo = args.repo.resolve()
    result = {
        "label": args.label,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": args.machine,
        "repo": str(repo),
        "help": None if args.skip_help else help_time(repo, args.runs, args.baseline_repo),
        "main": None if args.skip_main else main_job(repo, shlex.split(args.main_args)),
    }
    if args.out is not None:
        previous = json.loads(args.out.read_text()) if args.out.is_file() else []
        args.out.write_text(json.dumps([*previous, result], indent=2) + "\n")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
