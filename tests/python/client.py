#!/usr/bin/env python3
"""An independent WorldFly planner client, written against the .proto only.

It generates Python stubs from proto/worldfly/v1/planner.proto with
grpcio-tools (into a temporary folder), then calls Health, Info and Plan on a
running server and checks the answers. Used by tests/tests/python_client.rs;
also a starting point for users writing clients in other languages.

    python3 tests/python/client.py --addr 127.0.0.1:50051 [--api-key KEY]

Exit code 0 when every check passed; a message on stderr otherwise.
"""
import argparse
import importlib
import io
import os
import struct
import sys
import tempfile
import zlib

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_tools import protoc

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def generate_stubs(out_dir):
    proto_root = os.path.join(ROOT, "proto")
    rc = protoc.main([
        "grpc_tools.protoc",
        f"-I{proto_root}",
        f"--python_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        os.path.join(proto_root, "worldfly", "v1", "planner.proto"),
    ])
    if rc != 0:
        raise SystemExit(f"protoc failed with {rc}")
    for d in ("worldfly", os.path.join("worldfly", "v1")):
        open(os.path.join(out_dir, d, "__init__.py"), "a").close()
    sys.path.insert(0, out_dir)
    return (importlib.import_module("worldfly.v1.planner_pb2"), importlib.import_module("worldfly.v1.planner_pb2_grpc"))


def png_size(data):
    """Width and height from a PNG's IHDR chunk (checks the signature and CRC)."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise AssertionError("future frame is not a PNG")
    length, kind = struct.unpack(">I4s", data[8:16])
    body = data[16:16 + length]
    (crc,) = struct.unpack(">I", data[16 + length:20 + length])
    assert kind == b"IHDR" and zlib.crc32(kind + body) == crc, "bad PNG header"
    return struct.unpack(">II", body[:8])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--addr", required=True)
    ap.add_argument("--api-key")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        pb, pb_grpc = generate_stubs(tmp)
        channel = grpc.insecure_channel(args.addr, options=[("grpc.max_receive_message_length", 64 << 20)])
        grpc.channel_ready_future(channel).result(timeout=30)
        metadata = [("authorization", f"Bearer {args.api_key}")] if args.api_key else []

        health = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service="worldfly.v1.Planner"), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING, f"health: {health}"

        planner = pb_grpc.PlannerStub(channel)
        info = planner.Info(pb.InfoRequest(), metadata=metadata, timeout=10)
        assert info.history_length == 3 and info.chunk_length == 4, f"info: {info}"
        assert len(info.action_space) == 10, "action table should have 10 rows"
        assert list(info.action_space[1].vector) == [0, 3, 0, 0, 0, 0, 0, 0]
        # The message cap admits 3 raw RGB8 frames at the largest accepted side.
        assert info.max_message_bytes >= 3 * info.max_frame_side ** 2 * 3, f"info: {info}"

        w, h = 32, 24
        frames = [pb.Frame(width=w, height=h, encoding=pb.FRAME_ENCODING_RGB8,
                           data=bytes(((x * 7 + i * 31) % 256) for x in range(w * h * 3))) for i in range(3)]
        request = pb.PlanRequest(
            instruction="Fly forward and turn left at the red tower.",
            frames=frames,
            options=pb.PlanOptions(denoising_steps=2, return_future_frames=info.supports_future_frames, seed=7),
            episode_id="python-client", step=0)
        if info.odometry_conditioning:
            # Such a model refuses a Plan without it; at step 0 nothing has been flown yet.
            request.odometry.CopyFrom(pb.Odometry(distance_m=0.0, turned_deg=0.0, leg_distance_m=0.0))
        response = planner.Plan(request, metadata=metadata, timeout=60)
        assert len(response.actions) == info.chunk_length, f"got {len(response.actions)} actions"
        for a in response.actions:
            assert len(a.vector) == 8
        if info.supports_future_frames:
            assert len(response.future_frames) == info.chunk_length
            for f in response.future_frames:
                assert f.encoding == pb.FRAME_ENCODING_PNG
                assert png_size(f.data) == (f.width, f.height) == (info.image_width, info.image_height)
        assert response.timing.total_ms > 0
        assert response.seed == 7

        bad = pb.PlanRequest(instruction="x", frames=frames[:2], episode_id="python-client")
        try:
            planner.Plan(bad, metadata=metadata, timeout=10)
            raise AssertionError("two frames should be rejected")
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.INVALID_ARGUMENT, e
            assert "frames" in e.details(), e.details()
    print("python client: health, info, plan ok")


if __name__ == "__main__":
    main()
