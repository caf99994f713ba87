"""Benchmark of the discrete shell energy and its derivatives against GOAST (C++) figures.

Icospheres of 2562, 10242 and 40962 vertices, reference = ellipsoid with axes (1, 0.8, 0.6),
deformed = smooth bend plus small noise, eta = 1e-3, float64. Prints median wall times (ms)
and the ratio to the recorded single-thread GOAST figures (ratio < 1: faster than GOAST).

    python experiments/benchmarks/bench_shell.py [--repeats 7] [--threads N] [--device cpu|cuda] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import math
import time

import torch

from shellfit.mesh import icosphere
from shellfit.shell import DiscreteShell

# GOAST single-thread reference (ms): energy, dW/dS~, d2W/dS~2 assembled
GOAST = {2562: (0.91, 1.67, 39.2), 10242: (3.56, 6.65, 210.0), 40962: (14.5, 27.9, 939.0)}


def make_problem(subdiv: int, device, seed: int = 0):
    v, f = icosphere(subdiv)
    ref = v * torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    z = ref[:, 2]
    ang = 0.4 * z  # smooth bend about the y axis, growing with height
    de = ref.clone()
    de[:, 0] = ref[:, 0] * torch.cos(ang) + 0.3 * z * z
    de[:, 1] = ref[:, 1] * (1 + 0.1 * torch.sin(2 * math.pi * ref[:, 0]))
    de = de + 1e-3 * torch.randn(de.shape, generator=g, dtype=torch.float64)
    return ref.to(device), de.to(device), f


def median_ms(fn, repeats, sync):
    fn()
    sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return 1000 * ts[len(ts) // 2]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave default)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="3,4,5", help="icosphere subdivisions (4 -> 2562, 5 -> 10242, 6 -> 40962)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--compile", action="store_true", help="use torch.compile for the element kernels")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    rows = []
    print(f"device={dev} threads={torch.get_num_threads()} repeats={args.repeats}")
    hdr = f"{'verts':>6} {'what':<22} {'ours ms':>9} {'GOAST ms':>9} {'ratio':>7}"
    print(hdr)
    print("-" * len(hdr))
    for s in [int(x) + 1 for x in args.sizes.split(",")]:
        ref, de, f = make_problem(s, dev)
        nv = ref.shape[0]
        shell = DiscreteShell(f, eta=1e-3, compile=args.compile).to(dev)
        shell.pattern()  # topology set-up is done once, not timed
        shell.hessian_deformed(ref, de)
        anchors = GOAST.get(nv, (None, None, None))
        tasks = [
            ("energy", lambda: shell.energy_parts(ref, de), anchors[0]),
            ("grad dW/dS~", lambda: shell.grad_deformed(ref, de), anchors[1]),
            ("grad dW/dS", lambda: shell.grad_ref(ref, de), None),
            ("hessian d2W/dS~2", lambda: shell.hessian_deformed(ref, de), anchors[2]),
            ("hessian d2W/dS2", lambda: shell.hessian_ref(ref, de), None),
            ("hessian d2W/dSdS~", lambda: shell.hessian_mixed(ref, de), None),
        ]
        for name, fn, anchor in tasks:
            ms = median_ms(fn, args.repeats, sync)
            ratio = ms / anchor if anchor else None
            rows.append({"verts": nv, "what": name, "ms": ms, "goast_ms": anchor, "ratio": ratio})
            a = f"{anchor:9.2f}" if anchor else f"{'-':>9}"
            r = f"{ratio:7.2f}" if ratio else f"{'-':>7}"
            print(f"{nv:>6} {name:<22} {ms:9.2f} {a} {r}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": str(dev), "threads": torch.get_num_threads(), "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
