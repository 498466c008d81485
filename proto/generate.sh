#!/bin/sh
# Regenerate the checked-in Python code from the schema. The protoc is the one inside the pinned
# grpcio-tools (server/requirements.lock), so every checkout produces byte-identical files;
# tests/test_wire_generated.py fails when the checked-in files differ from what this script makes.
#
#   proto/generate.sh            write server/mouthpiece/wire/stream_pb2.py(.pyi)
#   proto/generate.sh OUT_DIR    write them into OUT_DIR instead (used by the drift test)
#
# TypeScript: see proto/README.md ("TypeScript") — the client generates its own code from the same file.
set -eu
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-"$ROOT/.venv/bin/python"}
OUT=${1:-"$ROOT/server/mouthpiece/wire"}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
"$PY" -m grpc_tools.protoc -I "$ROOT/proto" --python_out="$TMP" --pyi_out="$TMP" \
    "$ROOT/proto/mouthpiece/v1/stream.proto"
mkdir -p "$OUT"
cp "$TMP/mouthpiece/v1/stream_pb2.py" "$TMP/mouthpiece/v1/stream_pb2.pyi" "$OUT/"
