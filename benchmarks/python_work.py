"""The Python-side work per simulated second of an engine: C calls and torch calls.

The compiled engine's speed at training sizes is set less by arithmetic than by how many
times per simulated second Python crosses into C (each ctypes call ~2-5 us) or dispatches a
torch op (~2-8 us). This counts both over whole episodes, deterministically (a count, not a
time, so a loaded machine gives the same figure), and prints them per simulated second:

    python benchmarks/python_work.py [--feeder ieee37] [--task oscillation] [--batch 16] [--engine compiled]

C calls are counted by wrapping the ctypes functions that the env's components hold (the
compiled kernels of derbench.native); torch calls by a ``TorchFunctionMode`` (every torch
function and tensor method called from Python, the env's and TorchRL's own included).
"""

from __future__ import annotations

import argparse
import collections
import ctypes

import torch
from torch.overrides import TorchFunctionMode

import derbench

_FUNC = ctypes._CFuncPtr  # (the base class of every ctypes foreign function)


class _Counted:
    """A ctypes function that counts its calls under its name."""

    def __init__(self, fn, name: str, counts: collections.Counter):
        self._fn, self._name, self._counts = fn, name, counts

    def __call__(self, *args):
        self._counts[self._name] += 1
        return self._fn(*args)


class _Library:
    """A ctypes library whose functions count their calls."""

    def __init__(self, lib: ctypes.CDLL, counts: collections.Counter):
        self._lib, self._counts = lib, counts

    def __getattr__(self, name):
        return _Counted(getattr(self._lib, name), name, self._counts)


def count_c_calls(root, counts: collections.Counter) -> int:
    """Wrap every ctypes function or library held by derbench objects reachable from
    ``root`` (attributes, lists, tuples and dicts); returns how many were wrapped."""
    seen, todo, wrapped = set(), [root], 0
    while todo:
        obj = todo.pop()
        if id(obj) in seen:
            continue
        seen.add(id(obj))
        items = vars(obj).items() if hasattr(obj, "__dict__") and type(obj).__module__.startswith("derbench") else ()
        for key, value in list(items):
            if isinstance(value, _FUNC):
                setattr(obj, key, _Counted(value, value.__name__, counts))
                wrapped += 1
            elif isinstance(value, ctypes.CDLL):
                setattr(obj, key, _Library(value, counts))
                wrapped += 1
            elif isinstance(value, (list, tuple)):
                todo.extend(value)
            elif isinstance(value, dict):
                todo.extend(value.values())
            elif hasattr(value, "__dict__"):
                todo.append(value)
    return wrapped


class _TorchCalls(TorchFunctionMode):
    def __init__(self, counts: collections.Counter):
        super().__init__()
        self.counts = counts

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.counts[getattr(func, "__name__", str(func))] += 1
        return func(*args, **(kwargs or {}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="ieee37")
    ap.add_argument("--task", default="oscillation")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--engine", default="compiled", choices=("torch", "compiled", "opendss"))
    ap.add_argument("--top", type=int, default=12, help="list the most frequent calls of each kind")
    ap.add_argument("--per-call", action="store_true",
                    help="the compiled engine without its run loop (FeederSimulator._loop_in_c = False)")
    args = ap.parse_args()
    if args.per_call:
        from derbench.envs.simulator import FeederSimulator

        FeederSimulator._loop_in_c = False
    env = derbench.make_env(feeder=args.feeder, task=args.task, batch_size=(args.batch,), seed=0,
                            backend=args.engine)
    td = env.reset()
    c_calls: collections.Counter = collections.Counter()
    torch_calls: collections.Counter = collections.Counter()
    wrapped = count_c_calls(env, c_calls)
    action = torch.zeros(args.batch, env.action_spec.shape[-1])
    with _TorchCalls(torch_calls):
        for _ in range(env.cfg.n_steps):
            td = env.step(td.set("action", action))["next"]
    seconds, steps = env.cfg.episode_s, env.cfg.n_steps
    nc, nt = sum(c_calls.values()), sum(torch_calls.values())
    engine = args.engine + (" (per-call)" if args.per_call else "")
    print(f"{args.feeder} {args.task}, {engine} engine, B = {args.batch}, {steps} decisions over {seconds} "
          f"simulated s ({wrapped} ctypes entry points wrapped):")
    print(f"  C calls     {nc / seconds:8.1f} per simulated s  ({nc / steps:.0f} per decision)")
    print(f"  torch calls {nt / seconds:8.1f} per simulated s  ({nt / steps:.0f} per decision)")
    for title, counts in (("C", c_calls), ("torch", torch_calls)):
        for name, k in counts.most_common(args.top):
            print(f"    {title:5s} {k / seconds:8.2f} per s  {name}")


if __name__ == "__main__":
    main()
