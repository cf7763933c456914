#!/usr/bin/env python3
"""Collects the benchmark results of `scripts/bench-table.sh` into one Markdown table: each
row with its measurement, its peer or physical reference, the ratio to it, and its target.

    python3 scripts/bench_table.py OUT_DIR [CRITERION_DIR]

OUT_DIR holds what bench-table.sh wrote: machine.json (this script's probe of the machine's
peak: sgemm GFLOP/s on 1 and 2 threads, memory copy GB/s), ddqn-peer.json (PyTorch in
Python), parse.json, loop.json and replay.json (any may be missing: its rows say so).
CRITERION_DIR (default target/criterion) holds criterion's estimates of the micro benchmarks.
Writes OUT_DIR/table.md and prints it.
"""

import json
import os
import sys

# Work per item, counted from the networks' shapes (docs/performance.md, "What the numbers
# are made of").
# Encoder, one 60x13x3 grid: conv1 (1->8, kernel 6x3x3, stride 3 in time): 8*19*13*3 outputs
# x 54 MACs; conv2 (8->8, kernel 4x3x3, stride 2): 8*8*13*3 outputs x 288 MACs; fc 2496->64.
ENCODER_MACS = 8 * 19 * 39 * 54 + 8 * 8 * 39 * 288 + 2496 * 64
# Q head 71 -> 128 -> 64 -> 20, per state.
HEAD_MACS = 71 * 128 + 128 * 64 + 64 * 20
# One native update of a batch of 256: the online head on s and s' (512 rows), the target head
# on s' (256), backward through fc2 and fc1 (dW2, dA1, dW1; fc3's gradient touches only the
# taken action's row).
UPDATE_MACS = 512 * HEAD_MACS + 256 * HEAD_MACS + 256 * (64 * 128 + 64 * 128 + 128 * 71)
# A stored transition's payload: two 71-value f32 states, action, reward, done.
TRANSITION_PAYLOAD = 2 * 71 * 4 + 1 + 4 + 1


def load(path):
    try:
        with open(path) as f:
            lines = [json.loads(line) for line in f if line.strip().startswith("{")]
        return lines
    except FileNotFoundError:
        return []


def criterion(root):
    """full_id -> (median seconds per iteration, elements or bytes per iteration)."""
    out = {}
    for dirpath, _, files in os.walk(root):
        if os.path.basename(dirpath) != "new" or "estimates.json" not in files:
            continue
        with open(os.path.join(dirpath, "benchmark.json")) as f:
            b = json.load(f)
        with open(os.path.join(dirpath, "estimates.json")) as f:
            e = json.load(f)
        tp = b.get("throughput") or {}
        elems = tp.get("Elements", tp.get("Bytes", 1))
        out[b["full_id"]] = (e["median"]["point_estimate"] * 1e-9, elems)
    return out


def per_s(crit, key):
    """Items per second of a criterion benchmark, or None."""
    if key not in crit:
        return None
    secs, elems = crit[key]
    return elems / secs


def fmt(x, unit="", digits=0):
    if x is None:
        return "not run"
    return f"{x:,.{digits}f}{unit}"


def main():
    out_dir = sys.argv[1]
    crit = criterion(sys.argv[2] if len(sys.argv) > 2 else "target/criterion")
    machine = (load(os.path.join(out_dir, "machine.json")) or [{}])[0]
    peak1, peak2 = machine.get("sgemm_gflops_1"), machine.get("sgemm_gflops_2")
    copy_gbs = machine.get("copy_gb_s_1")
    loop_gbs = machine.get("loopback_gb_s")
    peers = {p["threads"]: p for p in load(os.path.join(out_dir, "ddqn-peer.json"))}
    parse = (load(os.path.join(out_dir, "parse.json")) or [None])[0]
    loops = {r["samples_per_insert"]: r for r in load(os.path.join(out_dir, "loop.json"))}
    replay = (load(os.path.join(out_dir, "replay.json")) or [None])[0]
    rows = []

    def row(what, measured, reference, ratio, target, met, command):
        rows.append((what, measured, reference, ratio, target, met, command))

    def verdict(ok):
        return "–" if ok is None else ("yes" if ok else "**no**")

    # Machine.
    row("machine: sgemm 2048² (MKL via PyTorch)", f"{fmt(peak1, ' GFLOP/s')} (1 thread), {fmt(peak2, ' GFLOP/s')} (2)",
        "the FLOP peak the network rows are measured against", "–", "–", "–", "scripts/bench_table.py --probe")
    row("machine: memory copy, 256 MB, 1 thread", fmt(copy_gbs, " GB/s", 1), "the bandwidth the parse row is measured against",
        "–", "–", "–", "scripts/bench_table.py --probe")
    row("machine: loopback TCP, one stream between two processes, 128 KiB writes", fmt(loop_gbs, " GB/s", 2),
        "the wire the replay rows are measured against", "–", "–", "–", "scripts/bench_table.py --loopback")

    # Parse.
    if parse:
        mb = parse["bytes"] / 1e6
        pmp_in, pd_in = mb / parse["pmp_inproc_s"], mb / parse["pandas_inproc_s"]
        bw = f"; {pmp_in / 1e3 / copy_gbs:.1%} of a 1-thread copy" if copy_gbs else ""
        row(f"parse + index, {mb:.0f} MB full-density window, in-process", f"{pmp_in:,.0f} MB/s",
            f"pandas.read_csv {pd_in:,.0f} MB/s{bw}", f"{parse['ratio_inproc']:.1f}×", "≥ 10× pandas",
            verdict(parse["ratio_inproc"] >= 10), "make bench-parse")
        row("parse + index, whole process", f"{mb / parse['pmp_wall_s']:,.0f} MB/s",
            f"pandas {mb / parse['pandas_wall_s']:,.0f} MB/s (interpreter start included)",
            f"{parse['ratio_wall']:.1f}×", "–", "–", "make bench-parse")
    else:
        row("parse + index", "not run", "pandas.read_csv", "–", "≥ 10× pandas", "–", "make bench-parse")
    fast = per_s(crit, "parse/fast_export_lines/us101-excerpt")
    if fast:
        frac = f"{fast / 1e9 / copy_gbs:.1%} of a 1-thread copy" if copy_gbs else "–"
        row("parse compute alone, one core, in memory (fast path, real excerpt)", f"{fast / 1e6:,.0f} MB/s",
            "memory copy, 1 thread", frac, "–", "–", "cargo bench -p pmp-common --bench parse")

    # Environment and grids.
    for name, label in (("excerpt", "real excerpt"), ("dense_synthetic", "dense synthetic")):
        v = per_s(crit, f"env/{name}/vec_env_step_pmp_64")
        row(f"env steps/s, one core, no network ({label}, 64 envs)", fmt(v), "–", "–", "–", "–",
            "cargo bench -p pmp-common --bench env")
    for name, label in (("us101-excerpt", "real excerpt"), ("dense-synthetic", "dense synthetic")):
        g = per_s(crit, f"grid/{name}/step_mask_and_build_pmp")
        row(f"grid builds/s, one core (occupancy mask + PMP build, {label})", fmt(g), "–", "–", "–", "–",
            "cargo bench -p pmp-common --bench grid")

    # Encoder.
    enc = per_s(crit, "encoder_forward_1_core/64")
    flops = 2 * ENCODER_MACS
    if enc:
        gf = enc * flops / 1e9
        frac = f"{gf / peak1:.0%} of 1-core sgemm peak" if peak1 else "–"
        row(f"encoder states/s, one core, batch 64 ({flops / 1e6:.2f} MFLOP/state)", f"{enc:,.0f} ({gf:.1f} GFLOP/s)",
            "FLOP peak", frac, "–", "–", "cargo bench -p pmp-model --bench encoder")
    nat = per_s(crit, "encoder_forward_native_1_core/64")
    if nat:
        gf = nat * flops / 1e9
        frac = f"{gf / peak1:.0%} of 1-core sgemm peak" if peak1 else "–"
        ratio = f"{nat / enc:.1f}× libtorch" if enc else "–"
        row(f"encoder states/s, native forward, one core, batch 64 ({flops / 1e6:.2f} MFLOP/state)",
            f"{nat:,.0f} ({gf:.1f} GFLOP/s)", "libtorch's forward (row above); FLOP peak",
            f"{ratio}, {frac}", "–", "–", "cargo bench -p pmp-model --bench encoder")
    act = per_s(crit, "actor_forward_t1/encoder_and_head_16_grids")
    if act:
        row("actor forward (encoder + head), one core, 16 grids", f"{act:,.0f} states/s ({1e6 / act:.0f} µs/state)",
            "–", "–", "–", "–", "cargo bench -p pmp-model --bench ddqn")

    # Learner.
    uflops = 2 * UPDATE_MACS
    for t in (1, 2):
        nat = per_s(crit, f"ddqn_update_b256_t{t}/native/128x64")
        lt = per_s(crit, f"ddqn_update_b256_t{t}/libtorch/128x64")
        peer = peers.get(t, {}).get("updates_per_s_median")
        peak = peak1 if t == 1 else peak2
        if nat is None:
            continue
        gf = nat * uflops / 1e9
        ref = f"PyTorch in Python {fmt(peer)}/s; libtorch autograd in Rust {fmt(lt)}/s"
        ratio = f"{nat / peer:.1f}× PyTorch" if peer else "–"
        frac = f"; {gf:.0f} GFLOP/s = {gf / peak:.0%} of peak" if peak else ""
        row(f"learner updates/s, batch 256, head 128×64, {t} thread{'s' if t > 1 else ''} ({uflops / 1e6:.1f} MFLOP/update)",
            f"{nat:,.0f}{frac}", ref, ratio, "≥ 3,000 (2 threads)" if t == 2 else "–",
            verdict(nat >= 3000) if t == 2 else "–", "cargo bench -p pmp-model --bench ddqn; scripts/ddqn_torch_bench.py")

    # Replay.
    draw = crit.get("replay_sample/draw_uniform/1048576")
    if draw:
        us = draw[0] * 1e6
        row("replay draw under the table's lock, 256 items from a 1 M-item table (uniform)",
            f"{us:,.0f} µs ({draw[1] / draw[0]:,.0f} items/s)", "the memory latency: 4 misses per item read one by one took 288–323 µs",
            "–", "–", "–", "cargo bench -p pmp-replay --bench sample")
    if replay:
        p, r = replay["pmp"], replay["reverb"]
        for key, name in (("inserts_per_s", "inserts/s"), ("samples_per_s", "sampled items/s")):
            ratio = p[key] / r[key] if r[key] else float("inf")
            wire = ""
            if loop_gbs:
                mbs = p[key] * p["item_bytes"] / 1e6
                wire = f"; {mbs:,.0f} MB/s, {mbs / 1e3 / loop_gbs:.0%} of the loopback"
            row(f"replay {name}, {p['clients']} clients, {p['item_bytes']} B items, loopback", f"{p[key]:,.0f}{wire}",
                f"Reverb {r[key]:,.0f}", f"{ratio:.1f}×", "≥ 50× Reverb", verdict(ratio >= 50), "make bench-replay")
    else:
        row("replay inserts/s and samples/s", "not run", "Reverb 0.14", "–", "≥ 50× Reverb", "–", "make bench-replay")

    # Whole loop.
    nat2 = per_s(crit, "ddqn_update_b256_t2/native/128x64")
    for spi, r in sorted(loops.items(), reverse=True):
        actors = [p for p in r["processes"] if p["name"].startswith("actor")]
        learner = [p for p in r["processes"] if p["name"] == "learner"]
        steps, updates = r["env_steps_per_s"], r["updates_per_s"]
        share, met = "–", "–"
        if actors and r.get("env_steps") and nat2:
            # What the actors would collect with both cores to themselves, at the CPU they spent
            # per step in this run, and what the learner does alone on both cores.
            cpu_per_step = sum(p["cpu_s"] for p in actors) / r["env_steps"]
            alone = 2.0 / cpu_per_step
            total = steps / alone + updates / nat2
            share = f"{total:.0%} (actors {steps / alone:.0%} of {alone:,.0f}/s, learner {updates / nat2:.0%} of {nat2:,.0f}/s)"
            met = verdict(total >= 0.7) if spi == 0 else "–"
        label = "free running" if spi == 0 else f"limiter at {spi} samples per insert"
        row(f"whole loop, {r['actors']} actors × {r['envs']} envs + learner + replay on 2 cores, {label} (median of {r.get('runs', '?')})",
            f"{steps:,.0f} env steps/s with {updates:,.0f} updates/s", "its two halves alone on the same cores", share,
            "≥ 70 %" if spi == 0 else "–", met, "make bench-loop")
        if spi == sorted(loops)[-1]:
            bpi = r.get("bytes_per_item")
            if bpi:
                row("bytes per stored transition (replay, in memory)", f"{bpi:,.0f} B", f"payload {TRANSITION_PAYLOAD} B",
                    f"{bpi / TRANSITION_PAYLOAD:.2f}×", "–", "–", "make bench-loop")
            procs = ", ".join(f"{p['name']} {p['peak_rss_mb']:.0f} MB" for p in r["processes"])
            row("peak resident memory per process (last loop run)", procs, "–", "–", "–", "–", "make bench-loop")
            if learner and r.get("updates"):
                row("CPU per unit of work in the loop", f"actors {1e6 * sum(p['cpu_s'] for p in actors) / r['env_steps']:.0f} µs/env step; learner {1e3 * learner[0]['cpu_s'] / r['updates']:.2f} ms/update (evaluations included)",
                    "–", "–", "–", "–", "make bench-loop")
    if not loops:
        row("whole loop", "not run", "–", "–", "≥ 70 %", "–", "make bench-loop")

    head = "| what | measured | peer or reference | ratio | target | met | command |\n|---|---|---|---|---|---|---|\n"
    body = "".join("| " + " | ".join(str(c) for c in r) + " |\n" for r in rows)
    table = head + body
    with open(os.path.join(out_dir, "table.md"), "w") as f:
        f.write(table)
    print(table)


def loopback(chunk=128 * 1024, seconds=2.0, runs=3):
    """Bytes/s one TCP stream carries over 127.0.0.1 between two processes (a sender writing
    `chunk`-byte buffers, a receiver reading into 1 MiB), best of `runs`: what a replay can
    hand its clients at most, before any framing, encoding or copying of its own."""
    import socket
    import time

    best = 0.0
    for _ in range(runs):
        srv = socket.socket()
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        pid = os.fork()
        if pid == 0:
            c = socket.create_connection(srv.getsockname())
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buf, end = b"\0" * chunk, time.perf_counter() + seconds
            while time.perf_counter() < end:
                c.sendall(buf)
            c.close()
            os._exit(0)
        conn, _ = srv.accept()
        buf, n, t0 = bytearray(1 << 20), 0, time.perf_counter()
        while k := conn.recv_into(buf):
            n += k
        best = max(best, n / (time.perf_counter() - t0))
        os.waitpid(pid, 0)
        conn.close()
        srv.close()
    return best


def probe(out_dir):
    """The machine's reference figures, written to OUT_DIR/machine.json."""
    import time

    import torch

    res = {}
    for t in (1, 2):
        torch.set_num_threads(t)
        a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
        for _ in range(3):
            a @ b
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(5):
                a @ b
            best = min(best, (time.perf_counter() - t0) / 5)
        res[f"sgemm_gflops_{t}"] = round(2 * 2048**3 / best / 1e9, 1)
    torch.set_num_threads(1)
    src = torch.empty(256 * 1024 * 1024 // 4 * 4, dtype=torch.uint8).fill_(1)
    dst = torch.empty_like(src)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        dst.copy_(src)
        best = min(best, time.perf_counter() - t0)
    # Read and write: 2 bytes moved per byte copied.
    res["copy_gb_s_1"] = round(2 * src.numel() / best / 1e9, 1)
    res["loopback_gb_s"] = round(loopback() / 1e9, 2)
    with open(os.path.join(out_dir, "machine.json"), "w") as f:
        f.write(json.dumps(res) + "\n")
    print(json.dumps(res))


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--probe":
        probe(sys.argv[2])
    elif len(sys.argv) > 1 and sys.argv[1] == "--loopback":
        print(json.dumps({"loopback_gb_s": round(loopback() / 1e9, 2)}))
    else:
        main()
