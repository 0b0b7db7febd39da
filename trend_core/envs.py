"""Meta-World v3 tasks: env factory, physics-state capture/restore and offscreen rendering.

Each reset draws fresh, seeded object/goal positions (Meta-World's MT1 would cycle 50 fixed
ones). The physics state captured per step is enough to re-render that step pixel-exactly in
another process: qpos, qvel, mocap pose per step, plus the episode's body/site placement.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

# The task table lives in trend_core/tasks.py; its names stay importable from here.
from trend_core.tasks import TASK_NAMES, TASKS, TaskSpec, task_spec  # noqa: F401

EPISODE_LENGTH = 500  # Meta-World's max_path_length; episodes end by truncation, never terminally


class MetaWorldEnv:
    """One Meta-World task with fresh random positions at every reset, seeded once.

    ``step`` returns (obs, true_reward, success, truncated). Observations are float32.
    """

    def __init__(self, task: str, seed: int, episode_length: int = EPISODE_LENGTH):
        spec = task_spec(task)
        ensure_gl_backend()  # before metaworld imports mujoco, which picks its GL backend at import
        import metaworld  # noqa: F401  (registers the gymnasium ids)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._gym = gym.make("Meta-World/goal_observable", env_name=task, seed=seed)
        self.env = self._gym.unwrapped
        # Fresh positions every reset instead of the 50 pre-generated ones.
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.task = task
        self.seed = seed
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.act_dim = int(self.env.action_space.shape[0])
        if (self.obs_dim, self.act_dim) != (spec.obs_dim, spec.act_dim):  # the networks are sized from the table
            raise ValueError(f"{task}: env has obs {self.obs_dim} / action {self.act_dim}, the task table says "
                             f"{spec.obs_dim} / {spec.act_dim}")
        self.env.max_path_length = min(int(self.env.max_path_length), episode_length)
        self.max_steps = int(self.env.max_path_length)
        self._first_reset = True
        self.t = 0
        import mujoco  # after ensure_gl_backend: mujoco picks its GL backend at import

        # What a segment keeps of the state each step, in mj_getState's order: one C call per step.
        self._state_spec = (mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL
                            | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
        self._get_state = mujoco.mj_getState
        m = self.env.model
        self.state_layout = (m.nq, m.nv, m.nmocap)
        self.state_size = int(mujoco.mj_stateSize(m, self._state_spec))

    @property
    def model(self):
        return self.env.model

    @property
    def data(self):
        return self.env.data

    def reset(self) -> np.ndarray:
        if self._first_reset:
            obs, _ = self.env.reset(seed=self.seed)
            self._first_reset = False
        else:
            obs, _ = self.env.reset()
        self.t = 0
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        obs, reward, _terminated, truncated, info = self.env.step(action)
        self.t += 1
        truncated = bool(truncated) or self.t >= self.max_steps
        return obs.astype(np.float32), float(reward), bool(info["success"]), truncated

    def capture(self) -> PhysicsStep:
        d = self.env.data
        return PhysicsStep(d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())

    def capture_into(self, row: np.ndarray) -> None:
        """This step's qpos, qvel, mocap_pos and mocap_quat side by side into ``row`` (float64,
        ``state_size`` long; :func:`split_state` takes them apart)."""
        self._get_state(self.env.model, self.env.data, row, self._state_spec)

    def placement(self) -> Placement:
        """The episode's randomised object/goal placement (constant within an episode)."""
        m = self.env.model
        return Placement(m.body_pos.copy(), m.site_pos.copy())

    def rng_state(self) -> dict:
        return self.env.np_random.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        self._first_reset = False  # the seed is already in the restored generator
        self.env.np_random.bit_generator.state = state

    def close(self) -> None:
        self._gym.close()


def make_env(env_cfg, seed: int) -> MetaWorldEnv:
    """Every env the project steps for a run (training, actors, evaluation, videos), from the run's
    ``[env]`` section (an ``EnvConfig``), so none is built with other settings by accident."""
    return MetaWorldEnv(env_cfg.task, seed, env_cfg.episode_length)


@dataclass
class PhysicsStep:
    qpos: np.ndarray
    qvel: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray


def split_state(states: np.ndarray, layout: tuple[int, int, int]) -> PhysicsStep:
    """Rows written by :meth:`MetaWorldEnv.capture_into` (steps, state_size), as copies per field."""
    nq, nv, nm = layout
    n = len(states)
    a, b, c = nq, nq + nv, nq + nv + 3 * nm
    return PhysicsStep(states[:, :a].copy(), states[:, a:b].copy(), states[:, b:c].reshape(n, nm, 3).copy(),
                       states[:, c:].reshape(n, nm, 4).copy())


@dataclass
class Placement:
    body_pos: np.ndarray
    site_pos: np.ndarray


def restore(env: MetaWorldEnv, placement: Placement, step: PhysicsStep) -> None:
    """Put ``env`` into a recorded state so that rendering reproduces the recorded frame."""
    import mujoco

    m, d = env.env.model, env.env.data
    m.body_pos[:] = placement.body_pos
    m.site_pos[:] = placement.site_pos
    d.qpos[:] = step.qpos
    d.qvel[:] = step.qvel
    d.mocap_pos[:] = step.mocap_pos
    d.mocap_quat[:] = step.mocap_quat
    mujoco.mj_forward(m, d)


def ensure_gl_backend() -> None:
    """Offscreen rendering needs EGL or OSMesa; default to EGL when the user set neither."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


class FrameRenderer:
    """Offscreen RGB frames of an env's current state, upright, from the task's camera.

    Shadows, reflections and skybox are off: 3-5x faster and irrelevant for preferences.
    """

    def __init__(self, env: MetaWorldEnv, width: int = 224, height: int = 224, camera: str | None = None):
        ensure_gl_backend()
        import mujoco

        self._mujoco = mujoco
        self.env = env
        self.camera = camera or task_spec(env.task).camera
        self._renderer = mujoco.Renderer(env.model, height, width)
        self._option = mujoco.MjvOption()

    def render(self) -> np.ndarray:
        mj = self._mujoco
        self._renderer.update_scene(self.env.data, camera=self.camera, scene_option=self._option)
        flags = self._renderer.scene.flags
        flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mj.mjtRndFlag.mjRND_SKYBOX] = 0
        # MuJoCo's offscreen buffer is bottom-up: flip to an upright image.
        return np.ascontiguousarray(self._renderer.render()[::-1])

    def close(self) -> None:
        self._renderer.close()
