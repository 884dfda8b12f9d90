"""Command line: ``advgym-evaluate`` (search for failures and estimate the failure probability) and ``advgym-replay``.

Thin by design: it parses, calls :mod:`advgym.evaluation.pipeline`, :mod:`advgym.report.writer` and
:mod:`advgym.engine.replay`, and prints. Bad input ends with one line ``<prog>: error: <problem>`` on
stderr and exit code 2, never a traceback; Ctrl-C ends with exit code 130 and says how to resume.
Exit codes of ``advgym-evaluate`` (:data:`EXIT_CODES`): 0 done (with ``--precision``: the precision
reached; with ``--certify-below``: certified p < p0); 2 bad input or an output directory another
evaluation is writing to; 3 a worker process died or Ray did not start (the finished episodes are
kept: run the same command again to resume); 4 ``--certify-below``: certified p > p0; 5
``--precision``/``--certify-below``: undecided at the cap (rerun with a larger ``--episodes`` to go
on from the log); 130 interrupted.

    advgym-evaluate --policy runs/cartpole/model.zip
    advgym-replay --failures advgym-out/cartpole-model-both-seed0/failures.csv --row 1 --video failure.gif
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym

from advgym.common.defaults import (
    COMPARISONS,
    DEFAULT_CONTINUATION_EPISODES,
    DEFAULT_EPISODES,
    ESTIMATORS,
    FALLBACK_EPISODES,
    MAX_PLANNED_EPISODES,
    MODES,
    NOISE_LEVELS,
)
from advgym.common.errors import SettingError
from advgym.common.text import escape_control
from advgym.wrappers.config import loads_json, shown
from advgym.wrappers.registry import USER, EnvSource, UntrustedCodeError, domain_for

EVALUATE = "advgym-evaluate"
REPLAY = "advgym-replay"
EXIT_CODES = {
    0: "done (with --precision: the precision reached; with --certify-below: certified p < p0)",
    2: "bad input (a missing or corrupt file, a bad value) or an --out another evaluation is writing to: nothing ran",
    3: "a worker process died or Ray did not start: the finished episodes are saved, run the same command again to "
    "resume",
    4: "--certify-below: certified p > p0 at 95 % (the agent fails the threshold)",
    5: "--precision or --certify-below: undecided when the cap (--episodes) was reached; rerun with a larger "
    "--episodes to go on from the episode log",
    130: "interrupted (Ctrl-C): run the same command again to resume",
}
"""What each exit code of ``advgym-evaluate`` means (also in its ``--help``)."""
TRUST = (
    "Trust: the SB3 .zip (--policy, and the run's checkpoints) and an rl-zoo3 run's vecnormalize.pkl are pickles, "
    "and loading one runs code from the file: evaluate only files you trust. advgym's own files (datasets, AVFs, "
    "episode logs, reports) are never unpickled."
)
"""The security note of both commands' ``--help``: every pickle advgym loads, by name."""
WORKERS_LOST = 3
"""The exit code when the episodes' workers died or could not start (:class:`~advgym.engine.episode.WorkerError`)."""
CERTIFIED_ABOVE = 4
"""The exit code when ``--certify-below p0`` certified p > p0."""
UNDECIDED = 5
"""The exit code when ``--precision`` or ``--certify-below`` reached the cap undecided."""


class UsageError(Exception):
    """A command-line mistake argparse found."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line, no usage dump; main() turns it into exit code 2
        raise UsageError(message)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {value}")
    return value


def _integer(text: str) -> int:
    """An integer (its range is the settings' to check: :class:`~advgym.evaluation.settings.EvaluationSettings`)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _number(text: str) -> float:
    """A number (its range is the settings' to check: :class:`~advgym.evaluation.settings.EvaluationSettings`)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def _alpha(text: str) -> float | str:
    """A number, or ``pilot`` (the adaptive estimator's choice per component); the settings check the range."""
    return "pilot" if text.strip() == "pilot" else _number(text)


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = loads_json(text, "")  # argparse names the flag
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object like '{{\"horizon\": 200}}', got {shown(text)}")
    return value


def _comparisons(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = [name for name in names if name not in COMPARISONS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown baseline {', '.join(unknown) or repr(text)}; use "
                                         f"{' and/or '.join(COMPARISONS)}, comma-separated")  # fmt: skip
    return names


def _add_action_mode(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--deterministic", dest="deterministic", action="store_true", default=True,
                       help="act deterministically (default)")  # fmt: skip
    group.add_argument("--stochastic", dest="deterministic", action="store_false",
                       help="sample actions, seeded by each episode's seed (default: deterministic)")  # fmt: skip


def _add_trust_env_code(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trust-env-code", action="store_true",
                        help="let the data files read (a dataset's meta.json, failures.csv, an rl-zoo3 args.yml or "
                        "config.yml, evaluation.json) choose the code the env runs: a 'module:id' env id, an "
                        "entry_point. Without it they may name only registered env ids and plain values; give it "
                        "only for files you trust (--env and --env-config are yours and need no flag)")  # fmt: skip


def evaluate_parser() -> argparse.ArgumentParser:
    """Build the ``advgym-evaluate`` argument parser."""
    budgets = ", ".join(f"{k.split('/')[-1]} {v}" for k, v in DEFAULT_EPISODES.items())
    p = _Parser(
        prog=EVALUATE,
        description="Search for catastrophic failures of an SB3 policy and estimate its failure probability "
        "(Uesato et al., ICLR 2019). With a policy inside a training run directory written by "
        "advgym.AVFDataCallback, nothing else is needed.",
        epilog=TRUST + " Every finished episode is appended to DIR/episodes.jsonl: after Ctrl-C or a crash, run the "
        "same command again and it continues where it stopped, with the same final result. Exit codes: "
        + "; ".join(f"{code} {meaning}" for code, meaning in EXIT_CODES.items())
        + ".",
    )
    p.add_argument(
        "--policy", required=True, metavar="ZIP", help="SB3 .zip to evaluate (the algorithm is read from the file)"
    )
    p.add_argument(
        "--env",
        metavar="ID",
        help="the id the policy was trained on (highway-fast-v0, Hopper-v5, ...: evaluated on that env "
        "itself) or an advgym domain id; 'module:id' imports the module first (default: the run's "
        "dataset/meta.json)",
    )
    p.add_argument("--env-config", type=_json_object, metavar="JSON",
                   help="keyword arguments the env was given in gym.make (highway-env: its config dict) (default: the "
                   "run's recorded wrapper config)")  # fmt: skip
    _add_trust_env_code(p)
    p.add_argument("--data", metavar="DIR", help="training FailureDataset directory (default: <run>/dataset)")
    p.add_argument(
        "--avf", metavar="DIR", help="fitted AVF directory (default: fit one on the data, cached in <run>/avf-cache)"
    )
    p.add_argument("--arch", choices=("mlp", "dnd"), default="mlp", help="AVF architecture to fit (default: mlp)")
    p.add_argument("--continuation-episodes", type=_integer, default=DEFAULT_CONTINUATION_EPISODES, metavar="N",
                   help="without training data or --avf: run the policy itself N episodes under exploration noise "
                   f"(levels {', '.join(f'{v:g}' for v in NOISE_LEVELS)} in turn) to fit the AVF on; they count in "
                   f"the cost (default: {DEFAULT_CONTINUATION_EPISODES})")  # fmt: skip
    p.add_argument("--harder-starts", action="store_true",
                   help="fit the AVF on continuation data that also run the policy itself, noise-free, from the "
                   "domain's harder starts (a wider P_X; the MuJoCo envs: their reset noise at 1.5x and 2x), in "
                   "place of the final agent's training data (refused where it would change nothing: with "
                   "--data, --avf, a checkpoint or --mode select, or on a domain without harder starts). It helps "
                   "a policy whose "
                   "rare failures come from its starts while its noisy versions fail another way: on the "
                   "committed InvertedDoublePendulum PPO the AVF then ranks failures at AUC 0.97 (0.67 from the "
                   "training data), but its interval can be wider than plain Monte Carlo's at small budgets "
                   "(6.1x at the default 1,000+300 episodes, 1.5x with --episodes 3000) (default: off)")  # fmt: skip
    p.add_argument("--mode", choices=MODES, default="both",
                   help="search: find a failure; estimate: failure probability; both (default); "
                   "select: rank the run's checkpoints (checkpoints/index.json)")  # fmt: skip
    p.add_argument("--episodes", type=_integer, metavar="N",
                   help=f"episode budget of each adversary and each estimator (default by env: {budgets}; "
                   f"others {FALLBACK_EPISODES}); a fixed budget plans its episodes ahead and takes at most "
                   f"{MAX_PLANNED_EPISODES:,}, a search or a --precision/--certify-below cap any number")  # fmt: skip
    target = p.add_mutually_exclusive_group()
    target.add_argument("--precision", type=_number, metavar="RHO",
                        help="estimate until a 95%% confidence sequence (valid however long the run) puts p within a "
                        "factor RHO (upper/lower <= RHO^2); --episodes is the cap (exit 5 if not reached)")  # fmt: skip
    target.add_argument("--certify-below", type=_number, metavar="P0",
                        help="estimate until a 95%% confidence sequence decides p < P0 (exit 0) or p > P0 (exit 4); "
                        "--episodes is the cap (exit 5: undecided)")  # fmt: skip
    p.add_argument("--estimator", choices=tuple(ESTIMATORS),
                   help="risk estimator: avf, importance sampling from q ∝ f^alpha p_X (default); adaptive, the "
                   "same stratified by the env's P_X components (sample_components) in two stages, the second's "
                   "allocation and alpha from the first's outcomes (advgym.estimation.stratified.AdaptiveAVFEstimator, "
                   "reported as avf-adaptive; needs an env with components; not with --precision, --certify-below "
                   "or --mode search/select); the peer methods, which steer by each episode's robustness and need "
                   "no AVF: cem, cross-entropy importance sampling (O'Kelly et al. 2018); cem-avf, the same started "
                   "from the AVF's proposal; ams, adaptive multilevel splitting on initial conditions (Norden et "
                   "al. 2019; --episodes caps it, and must cover its first 200 episodes); cem and ams run "
                   "without an AVF, cem-avf needs one; these need a domain with a latent map of P_X (CartPole, "
                   "humanoid, Synthetic)")  # fmt: skip
    p.add_argument("--method", choices=tuple(ESTIMATORS), metavar="NAME",
                   help="the same as --estimator (e.g. --method cem, --method ams); both naming two methods is "
                   "refused")  # fmt: skip
    p.add_argument("--alpha", type=_alpha, metavar="A",
                   help="exponent of the AVF estimator's proposal q ∝ f^alpha p_X (default: 0.5; with --estimator "
                   "adaptive: pilot, 1/2 in its first stage, then chosen per component; a number fixes it in every "
                   "stage)")  # fmt: skip
    p.add_argument("--workers", type=_integer, metavar="N",
                   help="rollout worker processes (default: one per CPU core; "
                   "with --backend ray, one per CPU of the cluster)")  # fmt: skip
    p.add_argument(
        "--seed", type=_integer, default=0, metavar="S", help="seed of every proposal and episode (default: 0)"
    )
    _add_action_mode(p)
    p.add_argument(
        "--out",
        metavar="DIR",
        help="output directory (default: advgym-out/<run>-<policy>-<mode>-seed<seed>; "
        "with --estimator adaptive, <mode>-adaptive)",
    )
    p.add_argument("--compare", nargs="?", const=COMPARISONS, type=_comparisons, metavar="LIST",
                   help="also run baselines on the same budget, to compare the AVF methods with: prioritized-replay "
                   "(a search that replays the training data's failures) and vmc (vanilla Monte Carlo: a search "
                   "and an estimate), comma-separated; --compare alone runs both (default: none, the episodes go "
                   "to the AVF search and estimate)")  # fmt: skip
    p.add_argument("--compare-vmc", action="store_true", help="the same as --compare vmc")
    p.add_argument(
        "--device", default="cpu", metavar="DEV", help="torch device for the policy and the AVF (default: cpu)"
    )
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="where episodes run: local processes (default) or a Ray cluster")  # fmt: skip
    p.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="Ray cluster address for --backend ray (default: start or find a local one)",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="hide the progress bars")
    p.add_argument("--no-video", dest="video", action="store_false",
                   help="do not render the GIF of each failure mode's representative failure into the report "
                   "(rendered off-screen by default; report.json's timings give its cost as video_s)")  # fmt: skip
    return p


def replay_parser() -> argparse.ArgumentParser:
    """Build the ``advgym-replay`` argument parser."""
    p = _Parser(
        prog=REPLAY,
        description="Re-run one episode from its initial condition and seed; exit 0 if it fails, 1 if it does not.",
        epilog=TRUST,
    )
    p.add_argument("--policy", metavar="ZIP", help="SB3 .zip (default with --failures: the row's policy)")
    p.add_argument("--env", metavar="ID", help="env id (default: the row's, or the policy's run directory)")
    p.add_argument("--env-config", type=_json_object, metavar="JSON", help="keyword arguments for gym.make")
    _add_trust_env_code(p)
    p.add_argument("--seed", type=_non_negative_int, metavar="S", help="episode seed")
    p.add_argument(
        "--initial-condition",
        metavar="X",
        help="x as comma-separated numbers; write --initial-condition=-0.1,0.2 when it starts with a minus",
    )
    p.add_argument("--failures", metavar="CSV", help="a failures.csv written by advgym-evaluate")
    p.add_argument(
        "--row", type=_positive_int, metavar="N", help="row of --failures to replay (its 'row' column, from 1)"
    )
    _add_action_mode(p)
    p.add_argument("--video", metavar="FILE", help="record the episode to this .gif or .mp4 (mp4 needs imageio-ffmpeg)")
    p.add_argument("--device", default="cpu", metavar="DEV", help="torch device for the policy (default: cpu)")
    return p


def _print(text: str = "", file: Any = None) -> None:
    """Print ``text`` with its control characters escaped: a path or a name from the input never drives the terminal."""
    print(escape_control(text), file=sys.stdout if file is None else file)


LONGEST_MESSAGE = 2000
"""An error line is cut to this many characters: each value in it is cut to 200 where it is named, this is the net."""


def _one_line(e: BaseException) -> str:
    text = " ".join((str(e) or type(e).__name__).split())
    text = text[len("Error: ") :] if text.lower().startswith("error: ") else text  # SB3's style; we say "error:"
    return text if len(text) <= LONGEST_MESSAGE else f"{text[:LONGEST_MESSAGE]}… ({len(text)} characters)"


def _warning_printer(prog: str) -> Any:
    def show(message: Warning | str, *_: Any, **__: Any) -> None:  # as warnings.showwarning is called
        _print(f"{prog}: warning: {' '.join(str(message).split())}", file=sys.stderr)

    return show


def _run(prog: str, body: Any, argv: list[str]) -> int:
    with warnings.catch_warnings():
        warnings.showwarning = _warning_printer(prog)  # one line each, without the source line
        return _run_body(prog, body, argv)


def _run_body(prog: str, body: Any, argv: list[str]) -> int:
    try:
        return int(body(argv))
    except UsageError as e:
        _print(f"{prog}: error: {_one_line(e)} (see {prog} --help)", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0) if isinstance(e.code, int) or e.code is None else 2
    except SettingError as e:  # a bad setting, named as this command spells it
        _print(f"{prog}: error: {' '.join(e.render(flag).split())}", file=sys.stderr)
        return 2
    except UntrustedCodeError as e:
        _print(f"{prog}: error: {_one_line(e)} (if you trust the file, --trust-env-code runs it)", file=sys.stderr)
        return 2
    except (ValueError, OSError, ImportError, gym.error.Error) as e:
        _print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
        return 2


# -- advgym-evaluate -------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """``advgym-evaluate``: returns the exit code (:data:`EXIT_CODES`: 0, 2, 3, 4, 5, 130)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return _run(EVALUATE, _evaluate, argv)


def _logged_episodes(out: Path) -> int:
    """The episodes in ``out``'s episode log so far (0 if there is none)."""
    from advgym.evaluation.pipeline import EPISODE_LOG

    try:
        with open(out / EPISODE_LOG, encoding="utf-8", errors="replace") as f:
            return sum(1 for line in f if line.strip() and line.endswith("\n"))  # a torn last line is not an episode
    except OSError:
        return 0


def _policy_pickles(policy: str | Path, zoo: Any) -> list[Path]:
    """The pickles loading ``policy`` loads: the zip, and the rl-zoo3 run's ``vecnormalize.pkl`` if it has one."""
    return [Path(policy), *([Path(zoo.vecnormalize)] if zoo is not None and zoo.vecnormalize is not None else [])]


def _pickles(inputs: Any, mode: str) -> list[Path]:
    """The pickles an evaluation loads: the policy's zip, the run's checkpoints (mode select), ``vecnormalize.pkl``."""
    found = _policy_pickles(inputs.policy, getattr(inputs, "zoo", None))
    if mode == "select" and inputs.run_dir is not None:
        found.insert(1, Path(inputs.run_dir) / "checkpoints" / "*.zip")
    return found


def _pickles_notice(prog: str, pickles: list[Path]) -> str:
    """The line both commands print before they load a pickle: which ones, and that they must be trusted."""
    return f"{prog}: loads the pickles {', '.join(map(str, pickles))} (they must be files you trust)"


def flag(setting: str) -> str:
    """A setting as the command line spells it: ``certify_below`` is ``--certify-below``."""
    return "--" + setting.replace("_", "-")


def _settings(cls: Any, **kwargs: Any) -> Any:
    """``EvaluationSettings(**kwargs)``, its errors in flags (:meth:`~advgym.common.errors.SettingError.render`)."""
    try:
        return cls(**kwargs)
    except SettingError as e:
        raise UsageError(e.render(flag)) from None


def _check_device(device: str) -> None:
    """Refuse a ``--device`` that torch cannot use here, in one line (before any work)."""
    if device == "cpu":  # the default, always there: no need to import torch (seconds) before the first line
        return
    import torch

    try:
        kind = torch.device(device).type
    except (RuntimeError, TypeError):
        raise UsageError(f"--device {device!r} is not a torch device: use cpu, cuda, cuda:N or mps") from None
    if kind not in ("cpu", "cuda", "mps"):
        raise UsageError(f"--device {device!r}: advgym runs policies on cpu, cuda or mps, not {kind}")
    if kind == "cuda" and not torch.cuda.is_available():
        raise UsageError(
            f"--device {device}: this torch has no CUDA device (a CPU-only build, or no GPU); use --device cpu"
        )
    if (
        kind == "cuda"
        and torch.device(device).index is not None
        and torch.device(device).index >= torch.cuda.device_count()
    ):
        raise UsageError(f"--device {device}: there are {torch.cuda.device_count()} CUDA devices here")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise UsageError(f"--device {device}: MPS is not available here; use --device cpu")


def _check_environment(device: str) -> None:
    """The checks every command makes before its first episode: MUJOCO_GL and ``--device``."""
    from advgym.engine.rendering import check_mujoco_gl

    check_mujoco_gl()
    _check_device(device)


def _chosen_estimator(args: argparse.Namespace) -> str:
    """``--estimator`` or its synonym ``--method`` (default avf); the two naming different methods is refused."""
    if args.estimator is not None and args.method is not None and args.estimator != args.method:
        raise UsageError(f"--estimator {args.estimator} and --method {args.method} name two methods; give one")
    return str(args.estimator or args.method or "avf")


def _evaluate(argv: list[str]) -> int:
    args = evaluate_parser().parse_args(argv)
    args.estimator = _chosen_estimator(args)
    _check_environment(args.device)
    if args.ray_address is not None:
        if args.backend != "ray":
            raise UsageError("--ray-address needs --backend ray")
        os.environ["RAY_ADDRESS"] = args.ray_address  # ray.init() connects to it
    from advgym.data.rundir import default_out_dir, resolve_inputs  # no torch: the first line comes in a second
    from advgym.evaluation.settings import EvaluationSettings  # no torch either: bad settings are refused first

    settings = _settings(EvaluationSettings,
        mode=args.mode, episodes=args.episodes, alpha=args.alpha, estimator=args.estimator,
        arch=args.arch, workers=args.workers, seed=args.seed, deterministic=args.deterministic,
        compare_vmc=args.compare_vmc or "vmc" in (args.compare or ()),
        compare_replay="prioritized-replay" in (args.compare or ()),
        device=args.device, backend=args.backend, continuation_episodes=args.continuation_episodes,
        precision=args.precision, certify_below=args.certify_below, harder_starts=args.harder_starts,
    )  # fmt: skip
    inputs = resolve_inputs(args.policy, env=args.env, env_config=args.env_config, data=args.data, avf=args.avf,
                            trust_code=args.trust_env_code)  # fmt: skip
    out = Path(args.out) if args.out else default_out_dir(inputs, args.mode, args.seed, args.estimator)
    estimator = "" if args.estimator == "avf" else f", estimator {args.estimator}"
    _print(f"{EVALUATE}: {inputs.policy} on {inputs.env_id}, mode {args.mode}{estimator}, seed {args.seed}; "
          f"output in {out}")  # fmt: skip
    _print(_pickles_notice(EVALUATE, _pickles(inputs, args.mode)))
    _print(f"{EVALUATE}: importing torch and Stable-Baselines3 …")
    sys.stdout.flush()
    from advgym.common.output_lock import output_lock
    from advgym.engine.episode import WorkerError
    from advgym.evaluation.pipeline import EPISODE_LOG, evaluate
    from advgym.report.html import plural
    from advgym.report.writer import command_line, summary, write_report

    command = command_line(EVALUATE, argv)
    try:
        with output_lock(out):  # one writer per output directory, from the first episode to the report
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # SB3/Gymnasium chatter about spaces and seeding
                result = evaluate(inputs, out, settings, progress=args.progress)
            report = write_report(result, command, videos=args.video)
    except KeyboardInterrupt:
        done = _logged_episodes(out)
        saved = f"{done} finished episodes are saved in {out / EPISODE_LOG}" if done else "no episode had finished yet"
        _print(
            f"\n{EVALUATE}: interrupted; {saved}.\nRun the same command again to resume where it stopped:\n  {command}",
            file=sys.stderr,
        )
        return 130
    except OSError as e:
        if e.errno not in _FULL:
            raise
        done = _logged_episodes(out)
        where = f"into {out}"
        if e.filename:
            name = Path(os.fsdecode(e.filename))
            where = f"into {out} ({name.relative_to(out)})" if name.is_relative_to(out) else str(name)
        what, fix = _FULL[e.errno]
        saved = f"it resumes from the {done} episodes in {out / EPISODE_LOG}" if done else "no episode had finished"
        raise OSError(f"{what} writing {where}; {fix} and run the same command again ({saved}): {command}") from None
    except WorkerError as e:  # not the input's fault, and nothing finished is lost: one line and how to go on
        done = _logged_episodes(out)
        saved = f"the {done} finished episodes are saved in {out / EPISODE_LOG}" if done else "no episode had finished"
        _print(f"{EVALUATE}: error: {_one_line(e)}; {saved}; to resume, run the same command again: {command}",
              file=sys.stderr)  # fmt: skip
        return WORKERS_LOST
    _print()
    _print(summary(result))
    cost = result.cost
    if cost.get("continuation_episodes"):
        _print(
            f"\ncost: {cost['continuation_episodes']} continuation episodes (the AVF's data: the policy under "
            f"exploration noise) + {cost['evaluation_episodes']} evaluation episodes = {cost['total_episodes']}"
        )
    if result.avf_quality.get("decision") != "ok":
        _print(f"\n{result.avf_quality.get('message', '')}")
    _print(
        f"\nwrote {out}/report.json, report.md, report.html, failures.csv "
        f"({plural(report['failures']['count'], 'failure')}), " + ", ".join(report["files"]["plots"])
    )
    if "videos" in report:
        rendered = [v for v in report["videos"]["videos"] if v["file"]]
        _print(f"rendered {len(rendered)} of {len(report['videos']['videos'])} failure videos in "
              f"{report['videos']['render_s']:.1f} s into {out}/videos (--no-video skips them)")  # fmt: skip
    return _anytime_exit(result)


_FULL = {errno.ENOSPC: ("no space left on device", "free some space"),
         errno.EDQUOT: ("disk quota exceeded", "free some space"),
         errno.EFBIG: ("file too large", "raise the file size limit (ulimit -f)")}  # fmt: skip
"""The write errors of a full disk (what happened, what to do), which the same command resumes from once there is
room."""


def _anytime_exit(result: Any) -> int:
    """Print how the anytime-valid estimate stopped and return its exit code (0 after a fixed-budget estimate)."""
    reported = result.estimates.get("avf") if result.avf is not None else result.estimates.get("vmc")
    if reported is None or reported.anytime is None:
        return 0
    for name, est in result.estimates.items():
        if est.anytime is not None:
            more = f"; raise {flag('episodes')} to go on" if est.anytime.reached_cap else ""
            _print(f"\n{name}: {est.anytime.message}{more}")
    stopped = reported.anytime.stopped
    return CERTIFIED_ABOVE if stopped == "above" else UNDECIDED if stopped == "cap" else 0


# -- advgym-replay ---------------------------------------------------------------------------------
def replay_main(argv: list[str] | None = None) -> int:
    """``advgym-replay``: 0 if the episode fails again, 1 if it does not, 2 for bad input."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return _run(REPLAY, _replay, argv)


def _read_failure_row(path: str, row: int | None) -> dict[str, str]:
    import csv

    if row is None:
        raise UsageError("--failures needs --row N (the 'row' column of the file)")
    if not Path(path).is_file():
        raise FileNotFoundError(f"failures file {path} does not exist; pass the failures.csv of an evaluation")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"{path} is not a failures.csv written by advgym-evaluate (not CSV text: {e})") from None
    if rows and not {"policy", "env", "seed", "initial_condition"} <= set(rows[0]):
        raise ValueError(f"{path} is not a failures.csv written by advgym-evaluate (missing columns)")
    for entry in rows:
        if entry.get("row") == str(row):
            return entry
    raise ValueError(f"{path} has no row {row}; it has rows 1..{len(rows)}")


def _row_env_config(path: str, row: int, entry: dict[str, str]) -> dict[str, Any]:
    """The ``env_config`` of a failures.csv row: a JSON object, or a one-line error naming the file and row."""
    text = entry.get("env_config") or "{}"
    value = loads_json(text, f"{path} row {row}: env_config")
    if not isinstance(value, dict):
        raise ValueError(f"{path} row {row}: env_config must be a JSON object of the env's options, got {shown(text)}")
    return value


def _row_deterministic(path: str, row: int, entry: dict[str, str]) -> bool:
    """The action mode a failures.csv row was recorded in: ``True`` or ``False``, nothing else."""
    text = entry.get("deterministic", "True")
    if text not in ("True", "False"):
        raise ValueError(f"{path} row {row}: deterministic must be True or False, got {shown(text)}")
    return text == "True"


def _row_seed(path: str, row: int, entry: dict[str, str]) -> int:
    try:
        return int(entry["seed"])
    except (TypeError, ValueError):
        raise ValueError(f"{path} row {row}: seed must be an integer, got {shown(entry['seed'])}") from None


def _parse_x(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(" ", "").strip("[]()").split(",") if v != ""]
    except ValueError:
        raise ValueError(f"--initial-condition must be comma-separated numbers, got {text!r}") from None


def _replay(argv: list[str]) -> int:
    args = replay_parser().parse_args(argv)
    if args.video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen MuJoCo; must be set before mujoco is imported
    _check_environment(args.device)
    policy, env_id, env_config = args.policy, args.env, args.env_config
    seed, x_text, deterministic = args.seed, args.initial_condition, args.deterministic
    recorded_build: Any = None
    source = USER  # who named the env: the user, or the failures.csv row (which may not choose code)
    if args.failures is not None:
        where = f"{args.failures} row {args.row}"
        source = EnvSource(env_id=None if env_id else f"{where}: env",
                           env_config=None if env_config is not None else f"{where}: env_config")  # fmt: skip
        entry = _read_failure_row(args.failures, args.row)
        recorded_build = _recorded_build(entry)
        policy = policy or entry["policy"]
        env_id = env_id or entry["env"]
        env_config = env_config if env_config is not None else _row_env_config(args.failures, args.row, entry)
        seed = _row_seed(args.failures, args.row, entry) if seed is None else seed
        x_text = x_text or entry["initial_condition"]
        deterministic = deterministic and _row_deterministic(args.failures, args.row, entry)
    if policy is None or seed is None or x_text is None:
        raise UsageError("give --policy, --seed and --initial-condition, or --failures FILE --row N")
    if args.trust_env_code:
        source = USER
    if env_id is None:
        from advgym.data.rundir import resolve_inputs

        inputs = resolve_inputs(policy, env_config=env_config, trust_code=args.trust_env_code)
        env_id, env_config, source = inputs.env_id, inputs.env_config, inputs.env_source
    from advgym.data.zoo import build_policy_for, find_zoo_run
    from advgym.engine.replay import replay_episode

    domain_for(env_id, env_config or {}, source=source)  # a row that names code is refused before anything loads
    if Path(policy).is_file():
        _print(_pickles_notice(REPLAY, _policy_pickles(policy, find_zoo_run(policy))))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        # Built as the evaluation built it: the policy's folder (rl-zoo3's vecnormalize.pkl, ...) applied.
        built = build_policy_for(policy, env_id, env_config or {}, deterministic=deterministic, device=args.device,
                                 source=source)  # fmt: skip
        outcome = replay_episode(built, env_id, _parse_x(x_text), seed, env_config or {}, deterministic, args.video,
                                 args.device, source=source)  # fmt: skip
    what = f"episode (seed {seed}) on {env_id}: {outcome.length} steps, return {outcome.episode_return:.4g}"
    if args.video:
        what += f"; video written to {args.video}"
    from advgym.common.versions import build, build_differences

    differences = [] if args.failures is None else build_differences(recorded_build, build())
    if outcome.failure:
        _print(f"{REPLAY}: failed again, as recorded: {what}")
        return 0
    _print(f"{REPLAY}: did NOT fail: {what}")
    if differences:
        _print(
            f"{REPLAY}: the failure was recorded on another build ({'; '.join(differences)}). One episode of a "
            "chaotic simulator can diverge from the last bit of a floating-point difference, so it need not "
            "replay across builds; the failure rate does. Exact replay holds on the build that recorded it."
        )
    return 1


def _recorded_build(entry: dict[str, str]) -> Any:
    """The build a failures.csv row was recorded on (its ``build`` column), None for files without one."""
    text = entry.get("build") or ""
    try:
        return json.loads(text) if text else None
    except json.JSONDecodeError:
        return None


if __name__ == "__main__":
    sys.exit(main())
