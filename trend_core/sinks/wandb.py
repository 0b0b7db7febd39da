"""Weights & Biases (optional: `pip install trend[wandb]`, then ``train.sinks = ["tensorboard", "wandb"]``).

Mirrors the TensorBoard sink the way W&B's ``sync_tensorboard`` does: the same ``<kind>/<field>``
tags against the same env-step axis, so the two dashboards show the same curves. W&B's own
settings come from its environment (WANDB_API_KEY, WANDB_ENTITY, WANDB_MODE=offline, ...).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trend_core.sinks import Sink, scalars


class WandbSink(Sink):
    def __init__(self, folder: Path, cfg: Any | None = None):
        super().__init__(folder, cfg)
        try:
            import wandb
        except ImportError:
            raise RuntimeError("metrics sink 'wandb' needs the wandb package: pip install 'trend[wandb]'") from None
        self._wandb = wandb
        run = getattr(cfg, "run", None) or folder.name
        project = getattr(getattr(cfg, "train", None), "wandb_project", None) or "trend"
        config = cfg.model_dump(mode="json") if cfg is not None else None
        # One W&B run per process that logs (learner, labeller), grouped by the TREND run.
        self._run = wandb.init(project=project, group=run, name=f"{run}/{folder.name}", dir=str(folder),
                               config=config, resume="allow", reinit=True)
        self._run.define_metric("env_steps")
        self._run.define_metric("*", step_metric="env_steps")

    def log(self, kind: str, step: int, wall_time: float, fields: dict[str, Any]) -> None:
        values = {f"{kind}/{k}": v for k, v in scalars(fields).items() if k != "env_steps"}
        if values:
            self._run.log({**values, "env_steps": step})

    def video(self, tag: str, frames: np.ndarray, step: int, fps: int) -> None:
        # The TensorBoard sink's GIF, from a file: W&B encodes numpy frames only with moviepy installed.
        from trend_core.sinks.tensorboard import gif_bytes

        path = self.folder / "wandb_media" / f"{tag.replace('/', '_')}_{step:09d}.gif"
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(gif_bytes(frames, fps))
        self._run.log({tag: self._wandb.Video(str(path)), "env_steps": step})

    def close(self) -> None:
        self._run.finish()


SINK = WandbSink
