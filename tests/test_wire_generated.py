"""The checked-in generated code is exactly what proto/generate.sh makes from the schema, and it imports."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from google.protobuf import __version__ as protobuf_version

REPO = Path(__file__).resolve().parents[1]
WIRE = REPO / "server" / "mouthpiece" / "wire"


def test_generated_code_matches_schema(tmp_path: Path) -> None:
    subprocess.run(["sh", str(REPO / "proto" / "generate.sh"), str(tmp_path)], check=True,
                   env={"PYTHON": sys.executable, "PATH": "/usr/bin:/bin"}, timeout=60)
    for name in ("stream_pb2.py", "stream_pb2.pyi"):
        fresh = (tmp_path / name).read_bytes()
        assert fresh == (WIRE / name).read_bytes(), (
            f"server/mouthpiece/wire/{name} differs from what proto/generate.sh makes from "
            f"proto/mouthpiece/v1/stream.proto: run proto/generate.sh and commit")


def test_generated_code_imports_with_installed_runtime() -> None:
    # A fresh interpreter, so the version check in the generated module runs for real.
    code = ("from mouthpiece.wire import stream_pb2 as pb; "
            "m = pb.ServerMessage(faps=pb.FapFrames(first_frame=3)); "
            "assert pb.ServerMessage.FromString(m.SerializeToString()).faps.first_frame == 3; "
            "print(pb.DESCRIPTOR.package)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"protobuf {protobuf_version}: {out.stderr}"
    assert out.stdout.strip() == "mouthpiece.v1"


def test_schema_cases_and_error_codes_match_python_enums() -> None:
    from mouthpiece.wire import codec
    from mouthpiece.wire import stream_pb2 as pb

    proto_codes = {v.name.removeprefix("ERROR_CODE_"): v.number for v in pb.ErrorCode.DESCRIPTOR.values}
    assert proto_codes == {c.name: int(c) for c in codec.ErrorCode}
    for c in codec.ErrorCode:
        if c is not codec.ErrorCode.UNSPECIFIED:
            assert codec.close_code(c) == 4000 + int(c)
            assert codec.CloseCode[c.name] == 4000 + int(c)
    client = {f.name: f.number for f in pb.ClientMessage.DESCRIPTOR.oneofs_by_name["message"].fields}
    server = {f.name: f.number for f in pb.ServerMessage.DESCRIPTOR.oneofs_by_name["message"].fields}
    # Tags are forever: this table changes only by additions.
    assert client == {"hello": 1, "audio": 2, "end": 3, "join": 4, "leave": 5, "mute": 6}
    assert server == {"ready": 1, "faps": 2, "error": 3, "end": 4, "room_state": 5, "presence": 6,
                      "participant_audio": 7, "participant_faps": 8}


def test_room_field_tags_are_pinned() -> None:
    """Fields added for exact relayed A/V sync: numbers are forever (first_sample is per audio message, so a
    one-byte tag; the participant's latency is low-rate, so >= 16), and older vectors decode with 0 = unknown."""
    from mouthpiece.wire import stream_pb2 as pb

    audio = {f.name: (f.number, f.type) for f in pb.ParticipantAudio.DESCRIPTOR.fields}
    assert audio == {"participant": (1, 13), "audio": (2, 11), "first_sample": (3, 4)}  # uint32, message, uint64
    part = {f.name: f.number for f in pb.Participant.DESCRIPTOR.fields}
    assert part["algorithmic_latency_samples"] == 16
    assert pb.Participant.DESCRIPTOR.fields_by_name["algorithmic_latency_samples"].type == 13  # uint32
    assert part["fap_batch_ms"] == 17  # the batching a participant receives (rooms), low-rate
    assert pb.Participant.DESCRIPTOR.fields_by_name["fap_batch_ms"].type == 1  # double, as Hello's
    assert max(n for k, n in part.items() if k not in ("algorithmic_latency_samples", "fap_batch_ms")) == 9
    vectors = REPO / "proto" / "vectors"
    old = pb.ServerMessage.FromString((vectors / "server_participant_audio.bin").read_bytes())
    assert old.participant_audio.first_sample == 0 and old.participant_audio.audio.sequence == 42
    new = pb.ServerMessage.FromString((vectors / "server_participant_audio_first_sample.bin").read_bytes())
    assert new.participant_audio.first_sample == (1 << 33) + 6880
    room = pb.ServerMessage.FromString((vectors / "server_room_state_latency.bin").read_bytes()).room_state
    assert [p.algorithmic_latency_samples for p in room.participants] == [1600, 2720]
