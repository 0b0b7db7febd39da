"""TensorBoard event files in the run folder (`tensorboard --logdir runs/`): every numeric field of
a record as the scalar ``<kind>/<field>`` at the record's env step; videos as animated GIFs.

Written synchronously with TensorBoard's own record framing (no writer thread), flushed per record,
so a killed process leaves a readable file.
"""

from __future__ import annotations

import io
import itertools
import os
import re
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from trend_core.sinks import Sink, scalars

_WRITERS = itertools.count()  # this process's writers, for unique file names
_TAG = re.compile(r"[^\w./-]")  # characters TensorBoard's tag names do not take (e.g. "labeller:failed")


def gif_bytes(frames: np.ndarray, fps: int) -> bytes:
    """An animated GIF (what TensorBoard's image dashboard plays) of (T, H, W, 3) uint8 frames."""
    from PIL import Image

    imgs = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=max(1, round(1000 / fps)),
                 loop=0)
    return buf.getvalue()


class TensorBoardSink(Sink):
    def __init__(self, folder: Path, cfg: Any | None = None):
        super().__init__(folder, cfg)
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.record_writer import RecordWriter

        self._Event, self._SessionLog, self._Summary = Event, SessionLog, Summary
        # TensorBoard's own naming: a new file per writer, never appended to by two. Readers take the
        # files in name order, so the per-process count is zero-padded: a resumed writer's file (".10")
        # must sort after the one it resumes (".9") when both start in the same second.
        name = (f"events.out.tfevents.{int(time.time()):010d}.{socket.gethostname()}.{os.getpid()}."
                f"{next(_WRITERS):06d}.trend")
        folder.mkdir(parents=True, exist_ok=True)
        self._writer = RecordWriter(open(folder / name, "ab"))  # noqa: SIM115 (open for the sink's life)
        self._write(Event(wall_time=time.time(), step=0, file_version="brain.Event:2"))

    def _write(self, event) -> None:
        self._writer.write(event.SerializeToString())
        self._writer.flush()

    def log(self, kind: str, step: int, wall_time: float, fields: dict[str, Any]) -> None:
        values = [self._Summary.Value(tag=_TAG.sub("_", f"{kind}/{k}"), simple_value=v)
                  for k, v in scalars(fields).items() if k != "env_steps"]
        if values:
            self._write(self._Event(wall_time=wall_time, step=step, summary=self._Summary(value=values)))

    def video(self, tag: str, frames: np.ndarray, step: int, fps: int) -> None:
        t, h, w = frames.shape[:3]
        image = self._Summary.Image(height=h, width=w, colorspace=3, encoded_image_string=gif_bytes(frames, fps))
        self._write(self._Event(wall_time=time.time(), step=step,
                                summary=self._Summary(value=[self._Summary.Value(tag=tag, image=image)])))

    def truncate_after(self, step: int) -> None:
        # TensorBoard's restart marker: readers drop every event at or after this step written before it.
        self._write(self._Event(wall_time=time.time(), step=step + 1,
                                session_log=self._SessionLog(status=self._SessionLog.START)))

    @classmethod
    def clear(cls, folder: Path) -> None:
        for p in folder.glob("events.out.tfevents.*"):
            p.unlink()

    def close(self) -> None:
        if not self._writer.closed:
            self._writer.close()


SINK = TensorBoardSink
