#!/usr/bin/env python3
"""The core against ONNX Runtime on one pinned core, in alternating rounds.

On a machine whose speed drifts (another tenant), figures taken one after the
other mislead; this runs ROUNDS rounds, each timing every handcount binary
given (`handcount bench --kernels KERNELS`) and then ONNX Runtime on the fully
fused int8 graph of the same blob (written by ../shared/peers/hcm_onnx.py,
QLinearConv / QLinearAdd / QGemm), all under `taskset -c CORE`, and prints the
medians of the round medians and each binary's per-round ratio to ONNX
Runtime. With --layers, each binary's per-step medians side by side (the
first binary is "before").

    python3 -m venv $VENV && $VENV/bin/pip install numpy pillow onnx onnxruntime
    $VENV/bin/python scripts/ab-onnxruntime.py [--rounds 12] [--runs 300] [--layers] BIN [BIN...]

The peer script reads blob format version 1 as it stood on 2026-12-24; a copy
made here accepts the header's scores and shape bytes (25, 26) and a
projection layer's familiarity offset (the last word of its record).
"""
import argparse
import os
import re
import statistics as st
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PEER = os.path.join(ROOT, "..", "shared", "peers", "hcm_onnx.py")
TIMER = r'''
import sys, time, numpy as np, onnxruntime as ort
so = ort.SessionOptions(); so.intra_op_num_threads = 1; so.inter_op_num_threads = 1
so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
s = ort.InferenceSession(sys.argv[1], so, providers=["CPUExecutionProvider"])
feed = {s.get_inputs()[0].name: np.random.default_rng(1).integers(0, 256, size=[4, 64, 64, 3], dtype=np.uint8)}
runs = int(sys.argv[2])
for _ in range(runs // 10): s.run(None, feed)
t = []
for _ in range(runs):
    t0 = time.perf_counter_ns(); s.run(None, feed); t.append(time.perf_counter_ns() - t0)
print(np.median(t) / 1e3)
'''
STEP = re.compile(r"\s+(\d+)\s+(.+?)\s+(\d+px \d+->\d+ k\d)\s+([\d.]+) us")


def peer_graph(model, work):
    """The fully fused int8 graph of `model`, written by a copy of the peer script."""
    src = open(PEER).read()
    src = src.replace('    if any(b[25:28]):\n        raise BlobError("reserved header bytes")',
                      '    if b[27]:\n        raise BlobError("reserved header bytes")')
    src = src.replace("if kind not in KIND or flags & ~3 or res0 or res1:",
                      "if kind not in KIND or flags & ~3 or res0 or (res1 and not flags & 2):")
    copy = os.path.join(work, "hcm_onnx.py")
    open(copy, "w").write(src)
    shape = os.path.basename(model)[:-4]
    subprocess.run([sys.executable, copy, "--shapes", shape, "--models", os.path.dirname(model),
                    "--out", work, "--no-time"], check=True, capture_output=True, cwd=ROOT)
    return os.path.join(work, f"{shape}_int8_u8.onnx")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bins", nargs="+")
    ap.add_argument("--model", default=os.path.join(ROOT, "models", "sphere.hcm"))
    ap.add_argument("--kernels", default="avx512-vnni")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--core", default="1")
    ap.add_argument("--layers", action="store_true")
    a = ap.parse_args()
    pin = ["taskset", "-c", a.core]
    with tempfile.TemporaryDirectory() as work:
        graph = peer_graph(a.model, work)
        timer = os.path.join(work, "timer.py")
        open(timer, "w").write(TIMER)
        core = {b: [] for b in a.bins}
        steps = {}
        ort = []
        for r in range(a.rounds):
            for b in a.bins:
                cmd = pin + [b, "bench", "--model", a.model, "--kernels", a.kernels, "--runs", str(a.runs)]
                out = subprocess.run(cmd + (["--layers"] if a.layers else []), check=True,
                                     capture_output=True, text=True).stdout
                core[b].append(float(re.search(re.escape(a.kernels) + r"\s+([\d.]+) us", out).group(1)))
                for m in filter(None, map(STEP.match, out.split("\n"))):
                    steps.setdefault((int(m[1]), m[2], m[3]), {k: [] for k in a.bins})[b].append(float(m[4]))
            ort.append(float(subprocess.run(pin + [sys.executable, timer, graph, str(a.runs)], check=True,
                                            capture_output=True, text=True).stdout))
            print(f"round {r}: " + "  ".join(f"{os.path.basename(b)} {core[b][-1]:.1f}" for b in a.bins)
                  + f"  onnxruntime {ort[-1]:.1f} us", flush=True)
    print(f"\nONNX Runtime int8 (fully fused): median of round medians {st.median(ort):.1f} us")
    for b in a.bins:
        ratio = [c / o for c, o in zip(core[b], ort)]
        print(f"{b}: {st.median(core[b]):.1f} us; / ONNX Runtime per round: median {st.median(ratio):.3f}"
              f" ({min(ratio):.2f}-{max(ratio):.2f})")
    if a.layers and len(a.bins) >= 2:
        first, last = a.bins[0], a.bins[-1]
        print("\n| layer | step | shape | before, us | after, us | after / before |\n| --- | --- | --- | --- | --- | --- |")
        for (i, step, shape), v in sorted(steps.items()):
            x, y = st.median(v[first]), st.median(v[last])
            print(f"| {i} | {step} | {shape} | {x:.1f} | {y:.1f} | {y / x:.2f} |")


if __name__ == "__main__":
    main()
