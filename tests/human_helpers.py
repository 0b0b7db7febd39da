"""A human-mode labeller process plus a stand-in learner session that publishes real queries."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from services.bus import trend_pb2 as pb
from services.bus.codec import decode_segment, encode_segment
from services.bus.keys import Keys
from services.bus.session import open_session
from services.config import BusConfig
from tests.svc_helpers import wait_for
from trend_core.envs import MetaWorldEnv
from trend_core.segments import SegmentRecorder

ROOT = Path(__file__).resolve().parents[1]
TOKENS = {"alice": "tok-alice", "bob": "tok-bob"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def segments(n: int, h: int = 20, seed: int = 0):
    env = MetaWorldEnv("button-press-v3", seed=seed, episode_length=h * n)
    rng = np.random.default_rng(seed)
    obs = env.reset()
    out = []
    for _ in range(n):
        rec = SegmentRecorder(h)
        rec.start(obs, env)
        for _ in range(h):
            a = rng.uniform(-1, 1, 4).astype(np.float32)
            obs, r, s, _ = env.step(a)
            rec.record(a, obs, r, s, env)
        out.append(rec.emit("a0", 0, 1))
    env.close()
    return out


def terminate(proc: subprocess.Popen | None) -> None:
    """SIGTERM a child still running, SIGKILL it after 20 s."""
    if proc and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()

class HumanLabeller:
    # Shuffle seed 3: the first leases are shown swapped, then not (random.Random(3)), so both are exercised.
    def __init__(self, run_dir: Path, overlap: float = 0.0, lease_s: float = 300, shuffle_seed: int = 3):
        self.run_dir = run_dir
        self.port, self.bus_port = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.bus_port}"
        self.env = dict(os.environ, MUJOCO_GL="egl", TREND_RUN="h", TREND_LABELLER__MODE="human",
                        TREND_LABELLER__HUMAN__PORT=str(self.port),
                        TREND_LABELLER__HUMAN__TOKENS=json.dumps(TOKENS).replace(":", "=").replace('"alice"', "alice")
                        .replace('"bob"', "bob"),
                        TREND_LABELLER__HUMAN__OVERLAP=str(overlap), TREND_LABELLER__HUMAN__LEASE_S=str(lease_s),
                        TREND_LABELLER__HUMAN__CLIP_SIZE="128", TREND_LABELLER__HUMAN__SHUFFLE_SEED=str(shuffle_seed),
                        # The OpenAPI fuzz pass sends hundreds of wrong tokens from one address; the
                        # throttle itself is tested in tests/test_http_hardening.py.
                        TREND_LABELLER__HUMAN__AUTH_MAX_FAILURES="100000",
                        TREND_BUS__LISTEN=json.dumps([self.endpoint]))
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = None

    def start(self) -> None:
        log = open(self.run_dir / "labeller.log", "ab")  # noqa: SIM115 (kept open for the child)
        self.proc = subprocess.Popen([sys.executable, "-m", "services.cli", "labeller", "--run-dir", str(self.run_dir)],
                                     env=self.env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        import httpx

        def up():
            try:
                return httpx.get(self.url + "/api/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 60, "the labelling page")

    def kill9(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def stop(self) -> None:
        terminate(self.proc)


class FakeLearner:
    """A real Zenoh session on the learner's side of the wire: publishes queries, collects labels."""

    def __init__(self, endpoint: str, bus: BusConfig | None = None):
        self.keys = Keys("h")
        self.session = open_session(bus or BusConfig(connect=[endpoint]))
        self.labels: dict[int, pb.PreferenceLabel] = {}
        self.asked: dict[int, pb.PreferenceQuery] = {}
        self.sub = self.session.declare_subscriber(self.keys.label_stream, self._on_label)

    def _on_label(self, sample) -> None:
        m = pb.PreferenceLabel()
        m.ParseFromString(sample.payload.to_bytes())
        self.labels[m.query_id] = m

    def wait_connected(self) -> None:
        wait_for(lambda: list(self.session.liveliness().get(self.keys.alive_all, timeout=1.0)), 30, "the labeller")

    def ask(self, qid: int, seg0, seg1) -> None:
        q = pb.PreferenceQuery(run="h", id=qid, task="button-press-v3", round=0, created=time.time())
        encode_segment(seg0, "h", "button-press-v3", out=q.seg0)
        encode_segment(seg1, "h", "button-press-v3", out=q.seg1)
        self.asked[qid] = q
        self.session.put(self.keys.query(qid), q.SerializeToString(), congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


class ReferenceClips:
    """The test's own rendering of each queried segment (same renderer and encoder settings as the
    labeller's, in this process), to say byte for byte which segment a served clip shows."""

    def __init__(self, clip_dir: Path, size: int = 128, fps: int = 20):
        from services.labeller.human import ClipRenderer

        self.renderer = ClipRenderer("button-press-v3", clip_dir, size, fps)

    def which(self, query: pb.PreferenceQuery, clip: bytes) -> int:
        """0 if ``clip`` is sigma_0 rendered, 1 if sigma_1; AssertionError if it is neither."""
        refs = [self.renderer.clip(query.id, w, query.SerializeToString()).read_bytes() for w in (0, 1)]
        assert refs[0] != refs[1], "the two segments render alike: the test could not tell them apart"
        assert clip in refs, "the served clip is neither segment of the query"
        return refs.index(clip)

    def close(self) -> None:
        self.renderer.close()


def true_returns(query: pb.PreferenceQuery) -> tuple[float, float]:
    return (float(decode_segment(query.seg0, query.seg0.run).rewards.sum()),
            float(decode_segment(query.seg1, query.seg1.run).rewards.sum()))


class LabellerProcess:
    """A labeller of any mode as its own process (run "h", Button-Press), listening for a FakeLearner."""

    def __init__(self, run_dir: Path, env: dict[str, str], run: str = "h"):
        self.run_dir = run_dir
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        # ``env`` wins, so a test may also replace the bus settings (e.g. a TLS client of a router).
        self.env = {**os.environ, "MUJOCO_GL": "egl", "TREND_RUN": run,
                    "TREND_BUS__LISTEN": json.dumps([self.endpoint]), **env}
        self.proc = None

    def start(self) -> None:
        log = open(self.run_dir / "labeller.log", "ab")  # noqa: SIM115 (kept open for the child)
        self.proc = subprocess.Popen([sys.executable, "-m", "services.cli", "labeller", "--run-dir", str(self.run_dir)],
                                     env=self.env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)

    def status(self) -> dict:
        try:
            return json.loads((self.run_dir / "labeller" / "status.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def stop(self) -> None:
        terminate(self.proc)
