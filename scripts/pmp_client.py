#!/usr/bin/env python3
"""Queries a PMP-DRL learner over gRPC with Python stubs generated from proto/ at start.

    .venv/bin/python scripts/pmp_client.py --learner 127.0.0.1:PORT [--json-only]

1. generates the `pmp.v1` stubs from proto/proto/pmp/v1/*.proto with grpc_tools.protoc into a
   temporary directory (or `--stubs-dir`), and imports them;
2. grpc.health.v1 Health/Check for "pmp.v1.Learner" must answer SERVING;
3. server reflection (grpc.reflection.v1, falling back to v1alpha) must list pmp.v1.Learner;
4. ListCheckpoints, printed as a table;
5. Act with one all-zero 60 x 13 x 3 float32 grid on the newest checkpoint of kind "ddqn"
   (`--kind`, or `--checkpoint NAME`): the reply must hold 20 Q values and an action < 20;
6. prints one JSON line with the results.

Exits with status 1 and a message naming the failed step on any failure.
Needs grpcio, grpcio-tools, grpcio-health-checking and grpcio-reflection (see the Makefile's
PY_PACKAGES).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PROTO_ROOT = REPO / "proto" / "proto"
SERVICE = "pmp.v1.Learner"
GRID_FLOATS = 60 * 13 * 3
ACTIONS = 20


class Failure(Exception):
    """A failed step; the message is what the user sees."""


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--learner", default=os.environ.get("PMP_LEARNER", "127.0.0.1:50052"),
                   help="learner address HOST:PORT (env PMP_LEARNER)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per call")
    p.add_argument("--kind", default="ddqn", help="checkpoint kind to act with")
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint name to act with (default: the newest of --kind)")
    p.add_argument("--proto-dir", type=Path, default=PROTO_ROOT,
                   help="include root holding pmp/v1/*.proto")
    p.add_argument("--stubs-dir", type=Path, default=None,
                   help="keep the generated stubs here (default: a temporary directory)")
    p.add_argument("--json-only", action="store_true", help="print only the JSON line")
    return p.parse_args(argv)


def generate_stubs(proto_root: Path, out: Path):
    """Runs grpc_tools.protoc on pmp/v1/*.proto; returns the (pb2, pb2_grpc) modules."""
    try:
        import grpc_tools
        from grpc_tools import protoc
    except ImportError as e:
        raise Failure(f"grpcio-tools is not installed ({e}); see the Makefile's PY_PACKAGES")
    protos = sorted(str(p.relative_to(proto_root)) for p in (proto_root / "pmp" / "v1").glob("*.proto"))
    if not protos:
        raise Failure(f"no .proto files under {proto_root / 'pmp' / 'v1'}")
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    out.mkdir(parents=True, exist_ok=True)
    rc = protoc.main([
        "grpc_tools.protoc",
        f"-I{proto_root}",
        f"-I{well_known}",
        f"--python_out={out}",
        f"--grpc_python_out={out}",
        *protos,
    ])
    if rc != 0:
        raise Failure(f"grpc_tools.protoc failed (exit {rc}) on {', '.join(protos)}")
    sys.path.insert(0, str(out))
    importlib.invalidate_caches()
    try:
        pb2 = importlib.import_module("pmp.v1.learner_pb2")
        pb2_grpc = importlib.import_module("pmp.v1.learner_pb2_grpc")
    except ImportError as e:
        raise Failure(f"cannot import the generated stubs from {out}: {e}")
    return protos, pb2, pb2_grpc


def rpc_failure(step, e):
    import grpc

    if isinstance(e, grpc.RpcError):
        return Failure(f"{step}: {e.code().name}: {e.details()}")
    return Failure(f"{step}: {type(e).__name__}: {e}")


def check_health(channel, timeout):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    try:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=SERVICE), timeout=timeout)
    except Exception as e:
        raise rpc_failure(f"health check of {SERVICE}", e)
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    if reply.status != health_pb2.HealthCheckResponse.SERVING:
        raise Failure(f"health check of {SERVICE}: {status}, expected SERVING")
    return status


def list_services(channel, timeout):
    """Service names from server reflection: grpc.reflection.v1, else v1alpha.

    grpcio-reflection ships only the v1alpha messages; v1 has the same messages (same field
    numbers) under another package, so the v1 method is called with them."""
    import grpc
    from grpc_reflection.v1alpha import reflection_pb2

    request = reflection_pb2.ServerReflectionRequest(list_services="")
    errors = []
    for version in ("v1", "v1alpha"):
        method = channel.stream_stream(
            f"/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo",
            request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
            response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
        )
        try:
            for reply in method(iter([request]), timeout=timeout):
                if reply.HasField("error_response"):
                    raise Failure(f"reflection ({version}): error {reply.error_response.error_code}: "
                                  f"{reply.error_response.error_message}")
                return version, sorted(s.name for s in reply.list_services_response.service)
            raise Failure(f"reflection ({version}): no reply")
        except grpc.RpcError as e:
            if e.code() == grpc.StatusCode.UNIMPLEMENTED:
                errors.append(f"{version}: UNIMPLEMENTED")
                continue
            raise rpc_failure(f"reflection ({version})", e)
    raise Failure("server reflection is not served (" + "; ".join(errors) + ")")


def main(argv=None):
    args = parse_args(argv)
    say = (lambda *a: None) if args.json_only else print
    tmp = None
    try:
        try:
            import grpc
        except ImportError as e:
            raise Failure(f"grpcio is not installed ({e}); see the Makefile's PY_PACKAGES")
        stubs = args.stubs_dir
        if stubs is None:
            tmp = tempfile.mkdtemp(prefix="pmp-stubs-")
            stubs = Path(tmp)
        protos, pb2, pb2_grpc = generate_stubs(args.proto_dir, stubs)
        say(f"stubs: {', '.join(protos)} -> {stubs}")

        channel = grpc.insecure_channel(args.learner, options=[
            ("grpc.max_receive_message_length", 64 << 20),
        ])
        try:
            grpc.channel_ready_future(channel).result(timeout=args.timeout)
        except grpc.FutureTimeoutError:
            raise Failure(f"cannot connect to the learner at {args.learner} within {args.timeout:g} s")

        health = check_health(channel, args.timeout)
        say(f"health: {SERVICE} {health}")

        reflection, services = list_services(channel, args.timeout)
        if SERVICE not in services:
            raise Failure(f"reflection ({reflection}) lists {services}, not {SERVICE}")
        say(f"reflection ({reflection}): {', '.join(services)}")

        stub = pb2_grpc.LearnerStub(channel)
        try:
            listing = stub.ListCheckpoints(pb2.ListCheckpointsRequest(), timeout=args.timeout)
        except Exception as e:
            raise rpc_failure("ListCheckpoints", e)
        checkpoints = list(listing.checkpoints)
        say(f"checkpoints: {len(checkpoints)}")
        if checkpoints:
            say(f"  {'name':<28} {'kind':<10} {'step':>10} {'phase':>5} {'bytes':>12}  created (unix ms)")
            for c in checkpoints:
                say(f"  {c.name:<28} {c.kind:<10} {c.step:>10} {c.phase:>5} {c.bytes:>12}  {c.created_unix_ms}")

        if args.checkpoint is not None:
            chosen = next((c for c in checkpoints if c.name == args.checkpoint), None)
            if chosen is None:
                raise Failure(f"no checkpoint named {args.checkpoint!r} among {[c.name for c in checkpoints]}")
        else:
            of_kind = [c for c in checkpoints if c.kind == args.kind]
            if not of_kind:
                raise Failure(f"no checkpoint of kind {args.kind!r} (kinds: "
                              f"{sorted({c.kind for c in checkpoints}) or 'none'})")
            chosen = max(of_kind, key=lambda c: (c.created_unix_ms, c.step, c.name))

        grid = bytes(4 * GRID_FLOATS)  # 60 x 13 x 3 float32 zeros, little endian
        # The ego state beside it: offset in lane, position on the road, heading, speed, route
        # command, lead gap, lead closing speed, traffic speed against the ego's
        # (common::grid::ego_state). Here: centred in its lane, on the road's centre, straight
        # ahead, at 20 m/s, no lane change asked for, a free lane ahead (gap 1, closing 0), no
        # traffic around (0). Networks trained without ego_state ignore it.
        ego = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]
        try:
            reply = stub.Act(pb2.ActRequest(checkpoint=chosen.name, grids=[grid], ego=ego),
                             timeout=args.timeout)
        except Exception as e:
            raise rpc_failure(f"Act on {chosen.name}", e)
        if len(reply.results) != 1:
            raise Failure(f"Act on {chosen.name}: {len(reply.results)} results for 1 grid")
        result = reply.results[0]
        q = list(result.q_values)
        if len(q) != ACTIONS:
            raise Failure(f"Act on {chosen.name}: {len(q)} Q values, expected {ACTIONS}")
        if result.action >= ACTIONS:
            raise Failure(f"Act on {chosen.name}: action {result.action} is not below {ACTIONS}")
        say(f"act ({chosen.name}, version {reply.version}): action {result.action} "
            f"({result.lateral}, {result.longitudinal}), max Q {max(q):.4f}")

        print(json.dumps({
            "learner": args.learner,
            "health": health,
            "reflection": reflection,
            "services": services,
            "checkpoints": [{"name": c.name, "kind": c.kind, "step": c.step, "phase": c.phase}
                            for c in checkpoints],
            "checkpoint": chosen.name,
            "version": reply.version,
            "action": result.action,
            "lateral": result.lateral,
            "longitudinal": result.longitudinal,
            "q_values": q,
        }))
        channel.close()
        return 0
    except Failure as e:
        print(f"pmp_client: {e}", file=sys.stderr)
        return 1
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
