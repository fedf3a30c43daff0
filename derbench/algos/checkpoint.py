"""Checkpoints and policy files: atomic, plain data, sealed with a digest, tied to their run.

* :func:`atomic_save` is ``torch.save`` through :func:`derbench.files.atomic_write` (temp file,
  fsync, ``os.replace``): a crash leaves the old file or the new one, never a partial file.
* :func:`load_file` reads with ``weights_only=True`` (no pickled code is ever run) and turns
  anything wrong with the file into one :class:`DerbenchError` line.
* Every checkpoint and policy file carries ``"sha256"``: the digest of its content
  (:func:`content_digest`: every key, number, string and tensor byte, in order). The loaders
  recompute it over what they loaded, so a flipped bit that changes a weight, a metadata
  value or the structure is refused instead of silently loading other numbers.
* A *checkpoint* (``checkpoint.pt``) is the trainer's state plus ``{"format", "version",
  "identity"}``; the identity (:func:`derbench.algos.config.run_identity`: algorithm, task,
  feeder, seed, config digest) must match the run that resumes from it.
* A *policy file* (``policy.pt``) is ``{"format", "version", "metadata", "arch",
  "state_dict"}``. :func:`load_policy` rebuilds the deterministic policy (normaliser inside)
  and checks it against what the caller expects.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule

from derbench.algos.policies import DeterministicPolicy, make_policy, to_module
from derbench.errors import DerbenchError, quoted
from derbench.files import atomic_write

__all__ = [
    "CHECKPOINT_FORMAT",
    "POLICY_FORMAT",
    "atomic_save",
    "content_digest",
    "load_checkpoint",
    "load_file",
    "load_policy",
    "policy_payload",
    "save_checkpoint",
    "save_policy",
    "seal",
]

POLICY_FORMAT = "derbench.policy"
POLICY_VERSION = 1
CHECKPOINT_FORMAT = "derbench.checkpoint"
CHECKPOINT_VERSION = 2  # 2: the state of torchrl's Trainer (derbench.algos.trainer.EpochTrainer)
IDENTITY_KEYS = ("algo", "task", "feeder", "seed", "config_sha256")
_ARCH_KEYS = (
    "kind",
    "obs_dim",
    "action_dim",
    "hidden",
    "activation",
    "bias",
    "squash",
    "action_low",
    "action_high",
    "std_floor",
)


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (temp file + fsync + ``os.replace``)."""
    return atomic_write(path, lambda f: torch.save(obj, f), binary=True)


def load_file(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)``; a file that cannot be read raises DerbenchError."""
    path = Path(path)
    if path.is_dir():
        raise DerbenchError(f"{path} is a folder, not a derbench file")
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with path.open("rb") as f:
            head = f.read(4)
    except OSError as err:
        raise DerbenchError(f"cannot read {path}: {err.strerror or err}") from None
    if head != b"PK\x03\x04":  # torch.save writes a zip archive
        what = "empty" if not head else "not a torch zip archive"
        raise DerbenchError(f"{path} is corrupt, truncated or not a derbench file ({what})")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a damaged file can make the unpickler raise anything
        first = f"{type(err).__name__}: {_first_line(err)}"
        raise DerbenchError(f"{path} is corrupt, truncated or not a derbench file ({first})") from None


# ----------------------------------------------------------------------------- digests
def content_digest(obj: Any) -> str:
    """sha256 over a canonical encoding of plain data: dicts (in order), lists, tuples,
    strings, numbers, None, dtypes and tensors (dtype, shape and every byte)."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def seal(payload: dict[str, Any]) -> dict[str, Any]:
    """``payload`` with its ``"sha256"`` entry (the digest of everything else) set."""
    body = {k: v for k, v in payload.items() if k != "sha256"}
    return {**body, "sha256": content_digest(body)}


def _verify(path: Path, data: dict[str, Any]) -> None:
    stored = data.get("sha256")
    if not isinstance(stored, str):
        raise DerbenchError(f"{path} carries no sha256 digest (written by an older derbench?); "
                            "it cannot be verified")
    try:
        actual = content_digest({k: v for k, v in data.items() if k != "sha256"})
    except DerbenchError:
        raise DerbenchError(f"{path} is corrupt (it holds values a derbench file never has)") from None
    if actual != stored:
        raise DerbenchError(f"{path} is corrupt: its content does not match its sha256 digest")


def _feed(h, obj: Any) -> None:
    if obj is None or isinstance(obj, bool):
        h.update(b"b" + repr(obj).encode() + b";")
    elif isinstance(obj, int):
        h.update(b"i" + str(obj).encode() + b";")
    elif isinstance(obj, float):
        h.update(b"f" + float.hex(obj).encode() + b";")
    elif isinstance(obj, str):
        raw = obj.encode("utf-8", "surrogatepass")
        h.update(b"s%d:" % len(raw) + raw)
    elif isinstance(obj, torch.dtype | torch.device):
        h.update(b"y" + str(obj).encode() + b";")
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"t{t.dtype}{tuple(t.shape)}:".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())
    elif isinstance(obj, dict):
        h.update(b"d%d{" % len(obj))
        for key, value in obj.items():
            _feed(h, key)
            _feed(h, value)
        h.update(b"}")
    elif isinstance(obj, list | tuple):
        h.update((b"l%d[" if isinstance(obj, list) else b"u%d(") % len(obj))
        for value in obj:
            _feed(h, value)
        h.update(b"]")
    else:
        raise DerbenchError(f"cannot digest a {type(obj).__name__}")


# ------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | os.PathLike, state: dict[str, Any], *, identity: dict[str, Any]) -> Path:
    """The trainer's ``state`` as a sealed checkpoint of the run ``identity``, atomically."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "identity": dict(identity),
        **state,
    }
    return atomic_save(seal(payload), path)


def _open(path: str | os.PathLike, fmt: str, version: int, what: str) -> tuple[Path, dict]:
    """The verified payload of a derbench file of format ``fmt`` and ``version``."""
    path = Path(path)
    data = load_file(path)
    if not isinstance(data, dict) or not _equal(data.get("format"), fmt):
        raise DerbenchError(f"{path} is not a derbench {what}")
    _verify(path, data)
    if not _equal(data.get("version"), version):
        raise DerbenchError(f"{path}: unsupported {what} version {_short(data.get('version'))}")
    return path, data


def load_checkpoint(
    path: str | os.PathLike, *, expect_identity: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A verified checkpoint (the trainer's state plus ``format``, ``identity``, ``sha256``).

    Raises DerbenchError for a corrupt or foreign file, and when ``expect_identity`` is given
    and the checkpoint belongs to another run (another algorithm, task, feeder, seed or config).
    """
    path, data = _open(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "checkpoint")
    identity = data.get("identity")
    epoch = data.get("epoch")
    if (
        not isinstance(identity, dict)
        or not isinstance(epoch, int)
        or isinstance(epoch, bool)
        or epoch < 0
        or not isinstance(data.get("trainer"), dict)
    ):
        raise DerbenchError(f"{path}: malformed checkpoint (identity/epoch/trainer)")
    if expect_identity is not None:
        mismatch = identity_mismatch(identity, expect_identity)
        if mismatch:
            raise DerbenchError(f"{path} belongs to another run ({mismatch}); it cannot resume this one")
    return data


def identity_mismatch(saved: dict[str, Any], expected: dict[str, Any]) -> str:
    """How two run identities differ ("" when they are the same run)."""
    diffs = [
        f"{key} {_short(saved.get(key))}, this run {_short(expected.get(key))}"
        for key in IDENTITY_KEYS[:-1]
        if not _equal(saved.get(key), expected.get(key))
    ]
    if not diffs and not _equal(saved.get("config_sha256"), expected.get("config_sha256")):
        diffs.append("its config differs")
    return "; ".join(diffs)


# ------------------------------------------------------------------------ policy files
def policy_payload(policy: DeterministicPolicy, metadata: dict[str, Any]) -> dict[str, Any]:
    """The sealed plain-data content of a policy file (``policy`` built by :func:`make_policy`)."""
    arch = policy.arch
    if arch is None:
        raise DerbenchError("the policy has no architecture description (build it with make_policy)")
    return seal({
        "format": POLICY_FORMAT,
        "version": POLICY_VERSION,
        "arch": dict(arch),
        "metadata": dict(metadata),
        "state_dict": {k: v.detach().clone() for k, v in policy.state_dict().items()},
    })


def save_policy(
    path: str | os.PathLike, policy: DeterministicPolicy, metadata: dict[str, Any]
) -> Path:
    """Write a policy file atomically."""
    return atomic_save(policy_payload(policy, metadata), path)


def load_policy(
    path: str | os.PathLike,
    *,
    expect_obs_dim: int | None = None,
    expect_task: str | None = None,
    expect_feeder: str | None = None,
) -> tuple[TensorDictModule, dict[str, Any]]:
    """Load a policy file as a deterministic ``observation -> action`` TensorDictModule.

    Returns ``(module, metadata)``; ``metadata`` holds ``algo, task, feeder, obs_dim,
    action_dim, config`` (and ``seed, identity, epoch`` for trained policies). Raises
    DerbenchError for a corrupt file (its digest does not match), a file that is not a
    policy, or a policy trained for another observation size, task or feeder.
    """
    path, data = _open(path, POLICY_FORMAT, POLICY_VERSION, "policy file")
    arch, meta, state = data.get("arch"), data.get("metadata"), data.get("state_dict")
    if not isinstance(arch, dict) or not isinstance(meta, dict) or not isinstance(state, dict):
        raise DerbenchError(f"{path}: malformed policy file (arch/metadata/state_dict missing)")
    missing = [k for k in _ARCH_KEYS if k not in arch]
    if missing:
        raise DerbenchError(f"{path}: malformed policy file (arch lacks {missing})")
    checks = (
        ("obs_dim", expect_obs_dim, arch["obs_dim"]),
        ("task", expect_task, meta.get("task")),
        ("feeder", expect_feeder, meta.get("feeder")),
    )
    for name, expected, actual in checks:
        if expected is not None and not _equal(actual, expected):
            raise DerbenchError(
                f"{path}: policy was trained for {name}={_short(actual)}, expected {expected!r}"
            )
    try:
        policy = make_policy(arch)
        policy.load_state_dict(state, strict=True)
    except Exception as err:  # whatever a malformed arch makes torch raise
        raise DerbenchError(
            f"{path}: policy weights do not match its architecture ({_first_line(err)})"
        ) from None
    policy.eval()
    meta = {**meta, "obs_dim": arch["obs_dim"], "action_dim": arch["action_dim"]}
    return to_module(policy), meta


def _short(value: Any) -> str:
    """``repr(value)`` on one short line (values read from a file may be anything)."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 60 else text[:57] + "..."


def _equal(value: Any, expected: Any) -> bool:
    """``value == expected`` for plain values; a tensor or other type in a file never matches."""
    return type(value) is type(expected) and value == expected


def _first_line(err: BaseException) -> str:
    return quoted(err)  # whole sentences: torch's reason follows its first line
