"""Options and helpers shared by the sub-commands: argument types that name their option,
a parser whose errors are one line, and the options of the commands that run episodes."""

from __future__ import annotations

import argparse
import os
import re
import shlex
from collections.abc import Callable
from pathlib import Path

from derbench.algos.config import SEED_MAX, TASKS
from derbench.envs.engine import CHOICES
from derbench.errors import DerbenchError
from derbench.limits import EPISODES_MAX, EPOCHS_MAX, REPS_MAX, SEEDS_MAX, THREADS_MAX

_ROLE = re.compile(r":[a-z]+:`~?([^`<]+?)(?: <[^`]*>)?`")  # :func:`x`, :mod:`~a.b` -> x, a.b
_LITERAL = re.compile(r"``([^`]+)``")


def plain_text(text: str) -> str:
    """A docstring's reStructuredText markup dropped, for ``--help``: ``:func:`x``` and
    ````x```` become ``x``."""
    return _LITERAL.sub(r"\1", _ROLE.sub(r"\1", text))


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written (line breaks kept, reStructuredText markup dropped); every
    option's help ends with its default, unless its text already says it (or that the option
    is required) or the option is a flag."""

    def _fill_text(self, text, width, indent):
        return super()._fill_text(plain_text(text), width, indent)

    def _get_help_string(self, action):
        text = action.help or ""
        if (not action.option_strings or action.nargs == 0 or action.required
                or action.default is argparse.SUPPRESS
                or "default" in text.lower() or "required" in text.lower()):
            return text
        value = action.default
        if value is None:
            shown = "none"
        elif isinstance(value, list | tuple):
            shown = " ".join(map(str, value)) or "none"
        else:
            shown = str(value)
        return f"{text} (default: {shown.replace('%', '%%')})"


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr, like derbench's own errors, and
    whose help shows every option's default (:class:`HelpFormatter`; its sub-commands' too)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def int_in(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer in ``lo..hi``; argparse names the option in the error."""

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            value = None
        if value is None or value < lo or (hi is not None and value > hi):
            bound = f"{lo}..{hi}" if hi is not None else f">= {lo}"
            raise argparse.ArgumentTypeError(f"expected an integer {bound}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def feeder_arg(text: str) -> str:
    """An argparse type: a feeder name, any case (``IEEE37`` -> ``ieee37``), or a manifest path."""
    from derbench.grid.manifest import available_feeders, feeder_name

    name = feeder_name(text)
    if not name.endswith(".toml") and name not in available_feeders():
        raise argparse.ArgumentTypeError(
            f"unknown feeder {text!r}; available: {', '.join(available_feeders())}")
    return name


feeder_arg.__name__ = "feeder"
seed_arg = int_in(0, SEED_MAX)
positive_int = int_in(1)
episodes_arg = int_in(1, EPISODES_MAX)
epochs_arg = int_in(1, EPOCHS_MAX)
reps_arg = int_in(1, REPS_MAX)
seeds_arg = int_in(1, SEEDS_MAX)
threads_arg = int_in(1, THREADS_MAX)


def interrupted_line(args: argparse.Namespace, argv: list[str], err) -> str:
    """The one line a command stopped by SIGINT / SIGTERM (``err``, an
    :class:`~derbench.interrupts.Interrupted`) prints: what is kept, and the exact command
    that goes on from there."""
    head = f"derbench {args.command}: stopped by {err.name}"
    folder = getattr(args, "resume", None) or getattr(args, "out", None)
    if args.command == "train" and folder is not None and (Path(folder) / "checkpoint.pt").is_file():
        cmd = ["derbench", "train", "--resume", str(folder)]
        for option, value in (("--epochs", args.epochs), ("--ray", args.ray),
                              ("--workers", args.workers)):
            if value is not None:
                cmd += [option, str(value)]
        if args.device != "cpu":
            cmd += ["--device", args.device]
        if args.no_progress:
            cmd.append("--no-progress")
        return f"{head}; its checkpoint is kept; resume with: {shlex.join(cmd)}"
    again = shlex.join(["derbench", *argv])
    if args.command == "train":
        return f"{head} before its first checkpoint; start it again with: {again}"
    if args.command == "leaderboard":
        return f"{head}; its finished cells are kept; go on with: {again}"
    return f"{head}; run it again with: {again}"


def error_line(err: BaseException) -> str:
    """One line for an error a command reports (no traceback)."""
    if isinstance(err, KeyError) and err.args:
        text = str(err.args[0])
    elif isinstance(err, OSError) and err.strerror and err.filename:
        text = f"{err.filename}: {err.strerror}"
    else:
        text = str(err)
    return " ".join(text.split()) or type(err).__name__


def set_torch_threads() -> int:
    """One torch intra-op thread unless ``$DERBENCH_THREADS`` says otherwise.

    The per-second tensors are small: extra threads only add spinning, and on a loaded 2-core
    machine they slowed episodes ~7x (docs/performance.md).
    """
    import torch

    raw = os.environ.get("DERBENCH_THREADS", "1")
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"DERBENCH_THREADS must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"DERBENCH_THREADS must be a positive integer, got {raw!r}")
    torch.set_num_threads(n)
    return n


def add_env_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run episodes."""
    p.add_argument("--feeder", type=feeder_arg, default="ieee37",
                   help="feeder name, any case (ieee13, ieee37, ieee123, ieee8500) or a manifest .toml")
    p.add_argument("--task", default="imbalance", choices=(*TASKS, "none"),
                   help="the attack of the episodes ('none': no attack)")
    p.add_argument("--attack", type=float, default=None, metavar="P",
                   help="compromised share in [0, 0.5] (default: the evaluation set's 10-40 %%)")
    p.add_argument("--policy", default="none",
                   help="'none' (no defence: the inverters' own curves) or a trained policy file / "
                        "run directory")
    p.add_argument("--seed", type=seed_arg, default=0, help=f"seed, 0..{SEED_MAX} (default 0)")
    p.add_argument("--backend", default="auto", choices=CHOICES, metavar="ENGINE",
                   help="simulation engine: 'auto' (default: the fastest present, 'compiled' on the "
                        "CPU, else 'torch'), 'compiled', 'torch' or 'opendss' (the reference)")
    p.add_argument("--scenarios", default="eval", choices=("eval", "heldout", "generalisation", "train"),
                   help="fixed evaluation set at PyCIGAR's windows (default), the same at held-out "
                        "windows, fresh training-like scenarios at 25/35/45 %% (generalisation), "
                        "or random training scenarios")


def load_policy_arg(spec: str, *, feeder: str, task: str):
    """``'none'`` -> None, else the deterministic policy saved at ``spec`` (file or run dir)."""
    if spec == "none":
        return None
    if not spec.strip() or "\0" in spec:
        raise DerbenchError(f"--policy {spec!r} is not a file or run folder")
    path = Path(spec)
    if path.is_dir():  # a run directory written by `derbench train`
        path = path / "policy.pt"
        if not path.is_file():
            raise FileNotFoundError(f"policy folder {spec!r} holds no policy.pt")
    if not path.exists():
        raise FileNotFoundError(f"policy {spec!r} does not exist")
    from derbench.algos import load_policy

    policy, _meta = load_policy(path, expect_obs_dim=9, expect_task=task, expect_feeder=feeder)
    return policy


def add_device_argument(p: argparse.ArgumentParser, *, what: str) -> None:
    """``--device D``: where the env's tensors, the policy and (training) the learner live."""
    p.add_argument(
        "--device", default="cpu", metavar="D",
        help=f"torch device of {what}: 'cpu' (default) or 'cuda[:i]'; with --backend torch the "
             "power flow runs there too ('compiled' and the OpenDSS power flow run on the CPU)",
    )


def add_ray_arguments(p: argparse.ArgumentParser, *, what: str, units: str = "the rollout's units") -> None:
    """``--ray [ADDRESS] --workers K --worker-cpus C`` (the optional extra derbench[ray]);
    ``units``: what bounds the default K."""
    p.add_argument(
        "--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
        help=f"run {what} on a Ray cluster: HOST:PORT of its head, or no address for a private "
             "cluster on this machine (needs pip install 'derbench[ray]'; the project's "
             "docs/scale-out.md)",
    )
    p.add_argument("--workers", type=positive_int, default=None, metavar="K",
                   help=f"with --ray: number of Ray workers (default: this machine's CPUs, "
                        f"at most {units})")
    p.add_argument("--worker-cpus", type=float, default=1.0, metavar="C",
                   help="with --ray: CPUs Ray reserves per worker (default 1)")


def ray_settings(args: argparse.Namespace):
    """The :class:`~derbench.cluster.RaySettings` of ``--ray``, or None without it."""
    if getattr(args, "ray", None) is None:
        if getattr(args, "workers", None) is not None:
            raise DerbenchError("--workers needs --ray")
        return None
    from derbench.cluster import RaySettings, require_ray

    require_ray()  # the extra is missing: say so before anything else
    return RaySettings(address=args.ray, workers=args.workers, worker_cpus=args.worker_cpus)
