import os

# Offscreen rendering on machines without a display; frames are flipped upright by our renderer.
os.environ.setdefault("MUJOCO_GL", "egl")
