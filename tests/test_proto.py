"""The committed generated code matches proto/trend.proto (regenerated with the pinned protoc)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_generated_python_is_fresh(tmp_path):
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{ROOT / 'proto'}", f"--python_out={tmp_path}",
                    f"--pyi_out={tmp_path}", str(ROOT / "proto" / "trend.proto")], check=True)
    for name in ("trend_pb2.py", "trend_pb2.pyi"):
        fresh = (tmp_path / name).read_text()
        committed = (ROOT / "services" / "bus" / name).read_text()
        assert fresh == committed, f"services/bus/{name} is stale: regenerate it from proto/trend.proto"


def test_generated_code_matches_the_protobuf_runtime():
    import google.protobuf

    from services.bus import trend_pb2

    assert google.protobuf.__version__.startswith("5.")
    assert trend_pb2.Segment.DESCRIPTOR.full_name == "trend.v1.Segment"
