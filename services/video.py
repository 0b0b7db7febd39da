"""`trend eval CKPT --video out.mp4`: episodes of a checkpoint's policy as an MP4, each frame captioned
with its episode, step, return so far and success, and a JSON sidecar (out.json) with every episode's
success and return. Frames come from the task's camera through the renderer and the H.264 encoder
the labelling clips use (trend_core.envs.FrameRenderer, services/labeller/render.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.labeller.render import caption, encode_mp4
from trend_core.envs import FrameRenderer, make_env
from trend_core.evaluation import eval_seed, evaluate, load_policy
from trend_core.provenance import provenance

CAPTION_MIN_WIDTH = 160  # narrower frames get no caption: the text would cover the scene


def sidecar_path(video: Path) -> Path:
    return video.with_suffix(".json")


def record_policy_video(checkpoint: str | Path, out: str | Path, episodes: int = 2, seed: int | None = None,
                        fps: int = 20, size: int | None = None) -> dict:
    """Render ``episodes`` deterministic-policy episodes of ``checkpoint`` into ``out`` (MP4); returns
    what the sidecar holds. ``size``: square frames of this many pixels (default env.render_width x
    env.render_height of the run's config)."""
    cfg, learner, ck = load_policy(checkpoint)
    env_seed = eval_seed(cfg) if seed is None else seed
    env = make_env(cfg.env, env_seed)
    width, height = (size, size) if size else (cfg.env.render_width, cfg.env.render_height)
    renderer = FrameRenderer(env, width, height, cfg.env.camera)
    frames: list[np.ndarray] = []
    starts: list[int] = []
    first_success: dict[int, int] = {}

    def on_step(ep: int, ret: float, ok: bool) -> None:
        if len(starts) == ep:
            starts.append(len(frames))
        t = len(frames) - starts[ep]
        if ok and ep not in first_success:
            first_success[ep] = t
        frame = renderer.render()
        if width >= CAPTION_MIN_WIDTH:
            frame = caption(frame, f"ep {ep + 1}/{episodes} t {t} R {ret:.0f}{' success' if ok else ''}")
        frames.append(frame)

    try:
        res = evaluate(learner, env, episodes, on_step)
    finally:
        renderer.close()
        env.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    encode_mp4(frames, out, fps)
    bounds = [*starts, len(frames)]
    doc = {"video": str(out), "checkpoint": str(checkpoint), "task": cfg.env.task,
           "env_steps": int(ck["learner"]["counters"]["env_steps"]), "env_seed": env_seed, "fps": fps,
           "width": width, "height": height, "frames": len(frames),
           "success_rate": res["success_rate"], "mean_return": res["mean_return"],
           "episodes": [{"episode": i, "success": res["successes"][i], "return": res["returns"][i],
                         "first_frame": bounds[i], "frames": bounds[i + 1] - bounds[i],
                         "first_success_step": first_success.get(i)} for i in range(episodes)],
           "provenance": provenance("cpu")}
    sidecar_path(out).write_text(json.dumps(doc, indent=1))
    return doc
