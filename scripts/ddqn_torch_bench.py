#!/usr/bin/env python3
"""The peer of `cargo bench -p pmp-model --bench ddqn`: the same Double DQN update written the
way a PyTorch user writes it, timed in the same process that runs it.

Shapes are the learner's defaults: a batch of 256 states of 71 values (64 embedding + 7 ego
features), head 71 -> 128 -> 64 -> 20 with ReLU, the double-Q target (online argmax on s',
target value), Huber loss (delta 1), clip_grad_norm_ 10, torch.optim.Adam at 1e-4 (its default
foreach implementation), target copy every 500 updates.

Prints one JSON line per thread count: median updates/s over REPEATS timed blocks of UPDATES
updates each (after a warm-up block).

    .venv/bin/python scripts/ddqn_torch_bench.py [--threads 1,2] [--updates 2000] [--repeats 5]
"""

import argparse
import copy
import json
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def head(inp, h1, h2, out=20):
    return nn.Sequential(nn.Linear(inp, h1), nn.ReLU(), nn.Linear(h1, h2), nn.ReLU(), nn.Linear(h2, out))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--updates", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--dim", type=int, default=71)
    ap.add_argument("--hidden", default="128,64")
    args = ap.parse_args()
    h1, h2 = (int(x) for x in args.hidden.split(","))
    torch.manual_seed(0)
    n, d = args.batch, args.dim
    # ReLU-like embeddings, as the actors send them.
    s = (torch.rand(n, d) - 0.5).clamp(min=0)
    s2 = (torch.rand(n, d) - 0.5).clamp(min=0)
    a = torch.randint(0, 20, (n,))
    r = torch.rand(n) * 10 - 5
    done = (torch.rand(n) < 0.02).float()
    gamma_n = 0.99 ** 15
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        online = head(d, h1, h2)
        target = copy.deepcopy(online)
        opt = torch.optim.Adam(online.parameters(), lr=1e-4)
        updates = 0

        def update():
            nonlocal updates
            with torch.no_grad():
                a_star = online(s2).argmax(1, keepdim=True)
                q_next = target(s2).gather(1, a_star).squeeze(1)
                y = r * 0.1 + q_next * (1 - done) * gamma_n
            q = online(s).gather(1, a.unsqueeze(1)).squeeze(1)
            loss = F.huber_loss(q, y, delta=1.0)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(online.parameters(), 10.0)
            opt.step()
            updates += 1
            if updates % 500 == 0:
                target.load_state_dict(online.state_dict())
            return loss.item()

        for _ in range(args.updates // 4):
            update()
        rates = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for _ in range(args.updates):
                update()
            rates.append(args.updates / (time.perf_counter() - t0))
        print(json.dumps({
            "peer": "pytorch",
            "torch": torch.__version__,
            "threads": threads,
            "batch": n,
            "shape": f"{d}x{h1}x{h2}x20",
            "updates_per_s_median": round(statistics.median(rates), 1),
            "updates_per_s_runs": [round(x, 1) for x in rates],
        }), flush=True)


if __name__ == "__main__":
    main()
