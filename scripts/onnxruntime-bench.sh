#!/usr/bin/env bash
# ONNX Runtime on the exported int8 graph, beside the core, on this machine:
# exports the blob (`handcount export-onnx`), makes a Python virtual
# environment with onnxruntime (pip, needs the network once; not part of
# CI), times one four-view inference with one thread (ORT_ENABLE_ALL,
# sequential; median, p10, p90 of RUNS after a warm-up), prints which
# operators ONNX Runtime fused the graph into, and checks that its counts on
# the golden captures are the core's. Then `handcount bench` times the core
# in the same run. Pin both to one core for figures to compare:
#
#   taskset -c 1 scripts/onnxruntime-bench.sh [MODEL.hcm] [RUNS]    (default models/sphere.hcm, 1000)
set -euo pipefail
model=${1:-models/sphere.hcm}; runs=${2:-1000}
bin=${HANDCOUNT:-target/release/handcount}
venv=${ORT_VENV:-${TMPDIR:-/tmp}/handcount-ort-venv}
[[ -x $bin ]] || cargo build -q --release -p handcount
[[ -x $venv/bin/python ]] || { python3 -m venv "$venv" && "$venv/bin/pip" install -q numpy pillow onnx onnxruntime; }
out=$(mktemp -d)
shape=$(basename "$model" .hcm)
$bin export-onnx --model "$model" --out "$out/$shape.onnx" >/dev/null
# The core's counts on the golden captures, to compare with.
golden=tests/golden/$shape
"$venv/bin/python" - "$out/$shape.onnx" "$runs" "$golden" <<'PY'
import json, os, sys, time
import numpy as np, onnxruntime as ort
from PIL import Image
path, runs, golden = sys.argv[1], int(sys.argv[2]), sys.argv[3]
so = ort.SessionOptions()
so.intra_op_num_threads = 1
so.inter_op_num_threads = 1
so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
so.optimized_model_filepath = path.replace(".onnx", ".opt.onnx")
sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
side = sess.get_inputs()[0].shape[1]
import onnx
ops = {}
for n in onnx.load(so.optimized_model_filepath).graph.node:
    ops[n.op_type] = ops.get(n.op_type, 0) + 1
print("ONNX Runtime", ort.__version__, "fused the graph into:", ", ".join(f"{v} {k}" for k, v in sorted(ops.items(), key=lambda kv: -kv[1])))
agree = total = 0
if os.path.isdir(golden):
    want = json.load(open(os.path.join(golden, "logits.json")))["logits"]
    for cap in sorted(want):
        views = [np.asarray(Image.open(os.path.join(golden, cap, f"{v}.png")).convert("RGB").resize((side, side))) for v in ("back", "front", "left", "right")]
        y = sess.run(None, {"views": np.stack(views).astype(np.uint8)})[0][0]
        agree += int(np.argmax(y) == int(np.argmax(want[cap]))); total += 1
    print(f"counts equal to the core's on {agree} of {total} golden captures")
x = np.random.default_rng(0).integers(0, 256, (4, side, side, 3), dtype=np.uint8)
for _ in range(max(runs // 10, 10)):
    sess.run(None, {"views": x})
t = []
for _ in range(runs):
    t0 = time.perf_counter(); sess.run(None, {"views": x}); t.append(time.perf_counter() - t0)
t = np.sort(np.array(t)) * 1e6
print(f"onnxruntime int8 (QDQ)  median {np.median(t):7.1f} us  p10 {np.percentile(t, 10):7.1f} us  p90 {np.percentile(t, 90):7.1f} us")
PY
$bin bench --model "$model" --runs "$runs"
rm -rf "$out"
