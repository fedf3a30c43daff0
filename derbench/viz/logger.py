"""A TorchRL logger backed by rerun: training scalars stream to a viewer and/or an .rrd file.

:class:`RerunLogger` is a :class:`torchrl.record.loggers.Logger`, so it plugs in wherever a
``CSVLogger`` does (``derbench.algos.train.train(..., logger=RerunLogger(...))``). Each scalar
``name`` is an entity ``/<exp_name>/<name>`` (``train/reward`` -> ``/train_run/train/reward``)
with one row per ``log_scalar`` call on the ``epoch`` timeline (the ``step`` argument) and on
``wall_time`` (seconds since the logger was created). ``log_hparams`` writes the config as a
static text document, ``log_histogram`` a bar chart, ``log_video`` image frames.

rerun batches the rows into chunks itself (the SDK's chunk batcher), so a few scalars per
epoch cost microseconds; nothing is sent per environment step.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import torch
from torchrl.record.loggers import Logger

from derbench.viz.blueprint import training_blueprint
from derbench.viz.recording import Recording, open_recording


class RerunLogger(Logger):
    """Log training metrics to rerun.

    Args:
        exp_name: entity root of the run's scalars (also the .rrd's stem). Default ``train_run``.
        log_dir: folder of the .rrd file ``<log_dir>/<exp_name>.rrd``; ``None`` with neither
            ``spawn`` nor ``connect``: ``./<exp_name>.rrd``.
        save: an explicit .rrd path (overrides ``log_dir``); ``False``: no file.
        spawn: also start a viewer and stream to it.
        connect: also stream to the viewer at this address (``host:port`` or a rerun URL);
            if nothing listens there the file still gets everything (and a warning says so).
        recording: an already open :class:`rerun.RecordingStream` to log into instead.
    """

    def __init__(
        self,
        exp_name: str = "train_run",
        log_dir: str | os.PathLike | None = None,
        *,
        save: str | os.PathLike | bool | None = None,
        spawn: bool = False,
        connect: str | None = None,
        recording: rr.RecordingStream | None = None,
    ) -> None:
        self._save, self._spawn, self._connect, self._given = save, spawn, connect, recording
        self._t0 = time.perf_counter()
        self._styled: set[str] = set()
        self._counts: dict[str, int] = {}
        self._flush_warned = False
        self.recording: Recording | None = None
        super().__init__(exp_name=exp_name, log_dir=str(log_dir) if log_dir is not None else None)

    # -- torchrl Logger interface -------------------------------------------------------
    def _create_experiment(self) -> rr.RecordingStream:
        if self._given is not None:
            return self._given
        save = self._save
        if save is None:
            if self.log_dir is not None:
                save = Path(self.log_dir) / f"{self.exp_name}.rrd"
            elif not (self._spawn or self._connect):
                save = f"{self.exp_name}.rrd"
        elif save is False:
            save = None
        self.recording = open_recording(
            save=save, spawn=self._spawn, connect=self._connect, blueprint=training_blueprint(self.exp_name),
            fallback=Path(self.log_dir or ".") / f"{self.exp_name}.rrd",
        )
        return self.recording.stream

    @property
    def file(self) -> Path | None:
        """The .rrd being written (None when only streaming or logging into a given stream)."""
        return self.recording.file if self.recording else None

    def _at(self, step: int | None, name: str) -> None:
        if step is None:
            step = self._counts.get(name, 0)
        self._counts[name] = int(step) + 1
        self.experiment.set_time("epoch", sequence=int(step))
        self.experiment.set_time("wall_time", duration=time.perf_counter() - self._t0)

    def _entity(self, name: str) -> str:
        return f"/{self.exp_name}/{name.strip('/')}"

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().item()
        path = self._entity(name)
        if path not in self._styled:
            self._styled.add(path)
            self.experiment.log(path, rr.SeriesLines(names=[name]), static=True)
        self._at(step, name)
        self.experiment.log(path, rr.Scalars(float(value)))

    def log_hparams(self, cfg) -> None:
        if hasattr(cfg, "items"):
            data = {str(k): v for k, v in cfg.items()}
        else:
            import dataclasses

            data = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else {"config": str(cfg)}
        lines = ["| field | value |", "|---|---|"] + [f"| {k} | `{v}` |" for k, v in data.items()]
        self.experiment.log(self._entity("hparams"), rr.TextDocument("\n".join(lines), media_type="text/markdown"),
                            rr.AnyValues(hparams_json=json.dumps(data, default=str)), static=True)

    def log_histogram(self, name: str, data: Sequence, **kwargs) -> None:
        step = kwargs.pop("step", None)
        bins = kwargs.pop("bins", 30)
        values = torch.as_tensor(data).detach().cpu().flatten().numpy()
        counts, _edges = np.histogram(values, bins=bins)
        self._at(step, name)
        self.experiment.log(self._entity(name), rr.BarChart(counts))

    def log_video(self, name: str, video: torch.Tensor, step: int | None = None, **kwargs) -> None:
        """``video`` ``[T, C, H, W]`` (or ``[B, T, C, H, W]``: the first one): one image per frame."""
        v = torch.as_tensor(video).detach().cpu()
        if v.dim() == 5:
            v = v[0]
        if v.dim() != 4:
            raise ValueError(f"log_video expects [T, C, H, W] frames, got shape {tuple(v.shape)}")
        frames = v.permute(0, 2, 3, 1).numpy()
        if frames.dtype != np.uint8:
            frames = np.clip(frames * (255.0 if frames.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        self._at(step, name)
        path = self._entity(name)
        for k, frame in enumerate(frames):
            self.experiment.set_time("frame", sequence=k)
            self.experiment.log(path, rr.Image(frame if frame.shape[-1] in (3, 4) else frame[..., 0]))
        self.experiment.reset_time()

    def log_str(self, name: str, value: str, step: int | None = None) -> None:
        self._at(step, name)
        self.experiment.log(self._entity(name), rr.TextLog(str(value)))

    # -- lifecycle ------------------------------------------------------------------------
    def flush(self, timeout: float | None = None) -> None:
        """Flush; a lost viewer never stops training (the file, if any, keeps everything)."""
        try:
            self.experiment.flush(timeout_sec=timeout if timeout is not None else 15.0)
        except Exception as err:  # noqa: BLE001 - rerun raises RuntimeError for a lost viewer
            if not self._flush_warned:
                self._flush_warned = True
                print(f"warning: RerunLogger: {str(err).strip().splitlines()[0]}", file=sys.stderr)

    def shutdown(self, timeout: float | None = None) -> None:
        if self._service_shutdown:
            return
        if self.recording is not None:
            self.recording.close()
        else:
            self.flush()
        self._service_shutdown = True

    def _checkpoint_state(self) -> dict:
        return {"counts": dict(self._counts)}

    def _load_checkpoint_state(self, state_dict: Mapping) -> None:
        self._counts.update(state_dict.get("counts", {}))

    def __repr__(self) -> str:
        where = self.recording.describe() if self.recording else "a given recording stream"
        return f"RerunLogger(exp_name={self.exp_name!r}, to {where})"

    def __del__(self) -> None:  # a logger dropped without shutdown still finishes its file
        try:
            if self.recording is not None:
                self.recording.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
