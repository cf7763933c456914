#!/usr/bin/env python3
"""The replay load of `replay/examples/replay_load.rs`, run on DeepMind Reverb.

A `reverb.Server` runs in its own process on 127.0.0.1 with one table (Uniform sampler, Fifo
remover, MinSize(1) rate limiter, `--capacity` items). `--clients` client processes, one
`reverb.Client` each, then run two phases of `--seconds` each:

1. insert: items of the same structure as a pmp `Transition` (two float32[dim] embeddings, an
   int32 action, a float32 reward, a bool done; 2 * 4 * dim + 12 bytes of payload), `--batch`
   items per batch. `--writer` picks the client API:
   - `legacy` (default, the fastest here): `client.writer(max_sequence_length=1)`, one
     `append` + `create_item(num_timesteps=1)` per transition and `flush()` after each batch
     (blocks until the batch is confirmed; Reverb keeps up to 25 items in flight meanwhile).
   - `trajectory`: `client.trajectory_writer(num_keep_alive_refs=1)` (the writer Reverb's
     docs point new code to): one `append` + `create_item` per transition, and after each
     batch `flush(block_until_num_items=(window - 1) * batch)`, so at most `--window` batches
     are unconfirmed, the window the pmp load generator keeps. About 40 % slower than
     `legacy` on this machine (Python cost of `history` and column refs per item).
   - `insert`: `client.insert` per transition (a writer per item; an order of magnitude
     slower, for reference).
   Counted: transitions confirmed by the server; the phase ends when every client has flushed.
2. sample: each client draws `--sample-batch` items per step for `--seconds`. `--sampler`:
   - `dataset` (default, the fastest here): `reverb.TrajectoryDataset.from_table_signature(
     ...).batch(K)`, the tf.data path Reverb recommends for training, with `--in-flight`
     samples requested ahead per worker (default 2 * K) and `--workers` workers.
   - `client`: `client.sample(table, num_samples=K, emit_timesteps=False)`, the plain Python
     client, K items per call, materialised as a list (about 8x slower than `dataset`).

Prints a table and, with `--json`, one JSON line
{"system": "reverb", "inserts_per_s": .., "samples_per_s": .., "item_bytes": .., "clients": ..}.

Run with the interpreter of `.venv-reverb` (dm-reverb 0.14.0, tensorflow 2.15.1); see
scripts/bench-replay.sh.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

# TensorFlow's start-up chatter (CUDA, oneDNN, CPU features) is noise here.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

TABLE = "replay"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=2, help="client processes")
    p.add_argument("--dim", type=int, default=64, help="float32 values per embedding")
    p.add_argument("--batch", type=int, default=64, help="transitions per insert batch")
    p.add_argument("--seconds", type=float, default=10.0, help="seconds per phase")
    p.add_argument("--sample-batch", type=int, default=256, help="items per sample call")
    p.add_argument("--window", type=int, default=4,
                   help="unconfirmed batches per client (trajectory writer)")
    p.add_argument("--capacity", type=int, default=1_000_000, help="table max_size")
    p.add_argument("--writer", choices=["legacy", "trajectory", "insert"], default="legacy")
    p.add_argument("--sampler", choices=["dataset", "client"], default="dataset")
    p.add_argument("--in-flight", type=int, default=0,
                   help="dataset sampler: max_in_flight_samples_per_worker (0: 2 * sample batch)")
    p.add_argument("--workers", type=int, default=-1,
                   help="dataset sampler: num_workers_per_iterator (-1: Reverb's choice)")
    p.add_argument("--port", type=int, default=0, help="server port (0: a free one)")
    p.add_argument("--json", action="store_true", help="also print one JSON line")
    a = p.parse_args(argv)
    for name in ("clients", "dim", "batch", "sample_batch", "window", "capacity"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    if a.seconds <= 0:
        p.error("--seconds must be positive")
    return a


def signature(dim, writer):
    """The table signature of one item. The legacy writer (and `client.insert`, which uses
    it) stores an item as a sequence of one step, so its columns carry a leading 1."""
    import tensorflow as tf

    t = [] if writer == "trajectory" else [1]
    return {
        "embedding": tf.TensorSpec(t + [dim], tf.float32),
        "action": tf.TensorSpec(t, tf.int32),
        "reward": tf.TensorSpec(t, tf.float32),
        "next_embedding": tf.TensorSpec(t + [dim], tf.float32),
        "done": tf.TensorSpec(t, tf.bool),
    }


def server_main(args, port_conn, stop):
    import reverb

    table = reverb.Table(
        name=TABLE,
        sampler=reverb.selectors.Uniform(),
        remover=reverb.selectors.Fifo(),
        max_size=args.capacity,
        rate_limiter=reverb.rate_limiters.MinSize(1),
        signature=signature(args.dim, args.writer),
    )
    server = reverb.Server(tables=[table], port=args.port or None)
    port_conn.send(server.port)
    port_conn.close()
    stop.wait()
    server.stop()


def make_steps(args, index):
    """`--batch` distinct transitions (numpy), client specific, not compressible to nothing."""
    import numpy as np

    rng = np.random.default_rng(1000 + index)
    steps = []
    for i in range(args.batch):
        steps.append({
            "embedding": rng.uniform(-0.5, 0.5, args.dim).astype(np.float32),
            "action": np.int32(i % 20),
            "reward": np.float32(i * 0.01),
            "next_embedding": rng.uniform(-0.5, 0.5, args.dim).astype(np.float32),
            "done": np.bool_(i % 50 == 49),
        })
    return steps


def insert_trajectory(client, args, steps, deadline):
    inserted = batches = 0
    pending_allowed = (args.window - 1) * args.batch
    with client.trajectory_writer(num_keep_alive_refs=1) as writer:
        while time.monotonic() < deadline:
            for step in steps:
                writer.append(step)
                writer.create_item(
                    TABLE, 1.0, {k: col[-1] for k, col in writer.history.items()})
            writer.flush(block_until_num_items=pending_allowed)
            inserted += len(steps)
            batches += 1
        writer.flush()  # everything confirmed before the clock stops
    return inserted, batches


def insert_legacy(client, args, steps, deadline):
    inserted = batches = 0
    with client.writer(max_sequence_length=1) as writer:
        while time.monotonic() < deadline:
            for step in steps:
                writer.append(step)
                writer.create_item(TABLE, num_timesteps=1, priority=1.0)
            writer.flush()
            inserted += len(steps)
            batches += 1
    return inserted, batches


def insert_single(client, args, steps, deadline):
    inserted = batches = 0
    while time.monotonic() < deadline:
        for step in steps:
            client.insert(step, {TABLE: 1.0})
        inserted += len(steps)
        batches += 1
    return inserted, batches


def sample_client(client, args, deadline):
    items = calls = 0
    k = args.sample_batch
    while time.monotonic() < deadline:
        got = list(client.sample(TABLE, num_samples=k, emit_timesteps=False))
        if len(got) != k:
            raise RuntimeError(f"sample returned {len(got)} items, asked for {k}")
        if calls == 0:
            # Flat columns in tree.flatten order of the step dict (keys sorted).
            # (The legacy writer stores each item as a sequence of one step: a leading 1.)
            shapes = sorted(tuple(col.shape)[1:] if args.writer != "trajectory" else
                            tuple(col.shape) for col in got[0].data)
            if shapes != [(), (), (), (args.dim,), (args.dim,)]:
                raise RuntimeError(f"sampled columns of shapes {shapes}")
        items += k
        calls += 1
    return items, calls


def sample_dataset(address, args, barrier):
    import reverb

    k = args.sample_batch
    in_flight = args.in_flight or 2 * k
    ds = reverb.TrajectoryDataset.from_table_signature(
        server_address=address, table=TABLE, max_in_flight_samples_per_worker=in_flight,
        num_workers_per_iterator=args.workers,
    ).batch(k, drop_remainder=True)
    it = ds.as_numpy_iterator()
    next(it)  # builds the pipeline and opens the streams before the clock starts
    barrier.wait()
    t0 = time.monotonic()
    deadline = t0 + args.seconds
    items = calls = 0
    while time.monotonic() < deadline:
        batch = next(it)
        if batch.data["embedding"].shape[-1] != args.dim or len(batch.data["embedding"]) != k:
            raise RuntimeError(f"sampled batch of shape {batch.data['embedding'].shape}")
        items += k
        calls += 1
    return items, calls, t0, time.monotonic()


def client_main(index, args, address, barrier, results):
    try:
        import reverb

        client = reverb.Client(address)
        client.server_info()  # connected before the clock starts
        steps = make_steps(args, index)
        insert = {"trajectory": insert_trajectory, "legacy": insert_legacy,
                  "insert": insert_single}[args.writer]
        barrier.wait()
        t0 = time.monotonic()
        n, calls = insert(client, args, steps, t0 + args.seconds)
        results.put(("insert", index, n, calls, t0, time.monotonic()))

        if args.sampler == "dataset":
            n, calls, t0, t1 = sample_dataset(address, args, barrier)
        else:
            barrier.wait()
            t0 = time.monotonic()
            n, calls = sample_client(client, args, t0 + args.seconds)
            t1 = time.monotonic()
        results.put(("sample", index, n, calls, t0, t1))
    except BaseException as e:  # reported to the parent, which fails the run
        results.put(("error", index, f"{type(e).__name__}: {e}"))
        barrier.abort()
        raise


def collect(results, phase, clients, procs, timeout):
    got = []
    end = time.monotonic() + timeout
    while len(got) < clients:
        try:
            r = results.get(timeout=1.0)
        except Exception:
            if time.monotonic() > end:
                raise RuntimeError(f"{phase}: timed out waiting for the clients")
            dead = [p for p in procs if p.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"{phase}: client process exited with {dead[0].exitcode}")
            continue
        if r[0] == "error":
            raise RuntimeError(f"client {r[1]}: {r[2]}")
        if r[0] != phase:
            raise RuntimeError(f"expected a {phase} result, got {r[0]}")
        got.append(r)
    items = sum(r[2] for r in got)
    calls = sum(r[3] for r in got)
    seconds = max(r[5] for r in got) - min(r[4] for r in got)
    return {"items": items, "calls": calls, "seconds": seconds,
            "per_s": items / seconds if seconds > 0 else 0.0}


def main(argv=None):
    args = parse_args(argv)
    ctx = mp.get_context("spawn")  # no TensorFlow or gRPC state forked into children
    stop = ctx.Event()
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    server = ctx.Process(target=server_main, args=(args, child_conn, stop), daemon=True)
    server.start()
    if not parent_conn.poll(120):
        server.terminate()
        sys.exit("reverb_bench: the Reverb server did not start within 120 s")
    port = parent_conn.recv()
    address = f"127.0.0.1:{port}"

    barrier = ctx.Barrier(args.clients)
    results = ctx.Queue()
    procs = [ctx.Process(target=client_main, args=(i, args, address, barrier, results), daemon=True)
             for i in range(args.clients)]
    for p in procs:
        p.start()
    startup = 180.0  # imports of TensorFlow in every process on a small machine
    try:
        insert = collect(results, "insert", args.clients, procs, startup + 3 * args.seconds)
        sample = collect(results, "sample", args.clients, procs, startup + 3 * args.seconds)
    except RuntimeError as e:
        for p in procs:
            p.terminate()
        stop.set()
        server.join(10)
        sys.exit(f"reverb_bench: {e}")
    for p in procs:
        p.join(30)

    info = None
    try:
        import reverb

        info = reverb.Client(address).server_info()[TABLE]
    except Exception as e:  # the numbers stand without it
        print(f"warning: server_info failed: {e}", file=sys.stderr)
    stop.set()
    server.join(30)
    if server.is_alive():
        server.terminate()

    item_bytes = 2 * 4 * args.dim + 12
    writer = f"{args.writer} writer" + (f", window {args.window}" if args.writer == "trajectory" else "")
    sampler = f"{args.sampler} sampler" + (
        f", {args.in_flight or 2 * args.sample_batch} in flight" if args.sampler == "dataset" else "")
    print(f"reverb load: {args.clients} clients, dim {args.dim} ({item_bytes} B/item), insert batch "
          f"{args.batch} ({writer}), sample batch {args.sample_batch} ({sampler}), "
          f"{args.seconds:g} s/phase")
    print(f"{'phase':<8} {'items':>12} {'calls':>9} {'seconds':>9} {'items/s':>14} {'MB/s':>10}")
    for name, r in (("insert", insert), ("sample", sample)):
        print(f"{name:<8} {r['items']:>12} {r['calls']:>9} {r['seconds']:>9.2f} {r['per_s']:>14.0f} "
              f"{r['per_s'] * item_bytes / 1e6:>10.1f}")
    if info is not None:
        print(f"server: size {info.current_size} / capacity {info.max_size}")
    if args.json:
        print(json.dumps({
            "system": "reverb",
            "inserts_per_s": insert["per_s"],
            "samples_per_s": sample["per_s"],
            "item_bytes": item_bytes,
            "clients": args.clients,
            "dim": args.dim,
            "batch": args.batch,
            "sample_batch": args.sample_batch,
            "seconds": args.seconds,
            "window": args.window,
            "writer": args.writer,
            "sampler": args.sampler,
            "inserted": insert["items"],
            "sampled": sample["items"],
        }))


if __name__ == "__main__":
    main()
