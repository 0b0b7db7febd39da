"""Re-rendering queried segments from their recorded physics state (actors never send frames)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from trend_core.envs import FrameRenderer, MetaWorldEnv, PhysicsStep, Placement, restore
from trend_core.segments import Segment


class SegmentRenderer:
    """One env + offscreen renderer per task, reused for every query of the run. Not thread-safe
    (a GL context belongs to its thread): call it from the labeller's loop only."""

    def __init__(self, task: str, width: int = 224, height: int = 224, camera: str | None = None):
        self.env = MetaWorldEnv(task, seed=0)
        self.env.reset()
        self.renderer = FrameRenderer(self.env, width, height, camera)

    def frames(self, seg: Segment, steps: list[int] | None = None) -> list[np.ndarray]:
        """Upright RGB frames of the given step indices (default: every recorded state)."""
        p = seg.physics
        if p is None or not hasattr(p, "qpos"):
            raise ValueError("segment carries no physics state to render")
        n = len(p.qpos)
        idx = list(range(n)) if steps is None else [s if s >= 0 else n + s for s in steps]
        placement = Placement(p.body_pos, p.site_pos)
        out = []
        for i in idx:
            restore(self.env, placement, PhysicsStep(p.qpos[i], p.qvel[i], p.mocap_pos[i], p.mocap_quat[i]))
            out.append(self.renderer.render())
        return out

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def crop_resize(frame: np.ndarray, crop: tuple[float, float, float, float] | None, size: int) -> np.ndarray:
    """Crop by fractions (left, top, right, bottom) of the frame, then resize to size x size."""
    from PIL import Image

    img = Image.fromarray(frame)
    if crop is not None:
        w, h = img.size
        img = img.crop((int(crop[0] * w), int(crop[1] * h), int(crop[2] * w), int(crop[3] * h)))
    if img.size != (size, size):
        img = img.resize((size, size), Image.Resampling.LANCZOS)
    return np.asarray(img)


def png_bytes(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def encode_mp4(frames, path, fps: int) -> None:
    """H.264 MP4 (yuv420p, every browser plays it) of RGB uint8 frames, written to a temp file and
    renamed so a reader never sees half a file. The labelling clips and `trend eval --video` use it."""
    import av

    path = Path(path)
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"}) as out:
        stream = None
        for f in frames:
            if stream is None:
                stream = out.add_stream("libx264", rate=fps)
                stream.height, stream.width = f.shape[:2]
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": "23", "preset": "veryfast"}
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        if stream is None:
            raise ValueError("no frames to encode")
        for packet in stream.encode():
            out.mux(packet)
    tmp.replace(path)


def caption(frame: np.ndarray, text: str) -> np.ndarray:
    """``text`` drawn on a dark band across the top of the frame (PIL's built-in font)."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    box = draw.textbbox((3, 2), text)
    draw.rectangle((0, 0, img.width, box[3] + 2), fill=(0, 0, 0))
    draw.text((3, 2), text, fill=(255, 255, 255))
    return np.asarray(img)
