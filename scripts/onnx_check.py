#!/usr/bin/env python3
"""Run a model written by `dcpt export` in ONNX Runtime on the inputs `dcpt forward` takes, print the largest
difference of each output from ours, and time both. Not part of CI (needs `pip install onnxruntime numpy`).

    dcpt export  --config C --weights W --out model.onnx
    dcpt forward --config C --weights W --inputs inputs.safetensors --out ours.safetensors
    python3 scripts/onnx_check.py --model model.onnx --inputs inputs.safetensors --outputs ours.safetensors \\
        --dcpt target/release/dcpt --config C --weights W

`inputs.safetensors` holds `input.template` and `input.search` (normalised NCHW f32, as `dcpt forward` reads
them); `ours.safetensors` is what `dcpt forward` wrote (`output.pred_boxes`, `output.score_map_tl`, ...). With
`--dcpt`, our forward is timed by `dcpt profile` (median tracker step: crop + forward + map back, so a slight
overestimate of the forward alone) on the same config and weights, fp32, in rounds alternating with ONNX
Runtime's so both see the same machine load.

Paper-size weights to try this on without a released checkpoint: `--make-weights OUT --from DEPTH2 --depth 12`
writes a checkpoint of the paper config whose layer i holds layer i mod 2 of the depth-2 reference weights
(`../shared/reference/dcpt_depth2_weights.safetensors`: paper widths, randomised gates and BatchNorm statistics).
"""

import argparse
import json
import os
import re
import statistics
import struct
import subprocess
import sys
import time

import numpy as np

DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "BF16": None, "I64": np.int64, "U8": np.uint8}
OUTPUTS = ["pred_boxes", "score_map_tl", "score_map_br"]


def read_safetensors(path):
    """name -> numpy array (BF16 widened to f32)."""
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    body = data[8 + n:]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        start, end = info["data_offsets"]
        raw = body[start:end]
        if info["dtype"] == "BF16":
            bits = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16
            arr = bits.view(np.float32)
        elif info["dtype"] in DTYPES:
            arr = np.frombuffer(raw, dtype=np.dtype(DTYPES[info["dtype"]]).newbyteorder("<"))
        else:
            sys.exit(f"{path}: tensor `{name}` has dtype {info['dtype']}, expected one of {sorted(DTYPES)}")
        out[name] = arr.reshape(info["shape"])
    return out


def write_safetensors(path, tensors):
    header, offset, chunks = {}, 0, []
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name])
        dtype = {np.dtype(np.float32): "F32", np.dtype(np.int64): "I64"}[arr.dtype]
        raw = arr.astype(arr.dtype.newbyteorder("<")).tobytes()
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + len(raw)]}
        offset += len(raw)
        chunks.append(raw)
    head = json.dumps(header).encode()
    head += b" " * (-len(head) % 8)
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(head)))
        f.write(head)
        for c in chunks:
            f.write(c)
    os.replace(tmp, path)


def make_weights(source, depth, out):
    """The depth-2 reference weights spread over `depth` layers (layer i from layer i mod 2)."""
    src = read_safetensors(source)
    layered = re.compile(r"^(backbone\.(?:blocks|prompt_blocks|prompt_norms|prompt_feature_gates|prompt_gates))\.(\d+)\.(.*)$")
    per_layer, rest = {}, {}
    for name, arr in src.items():
        arr = arr.astype(np.int64 if arr.dtype == np.int64 else np.float32)
        m = layered.match(name)
        if m:
            per_layer.setdefault(m.group(1), {}).setdefault(int(m.group(2)), {})[m.group(3)] = arr
        else:
            rest[name] = arr
    tensors = dict(rest)
    for group, layers in per_layer.items():
        count = depth - 1 if group.endswith("prompt_gates") else depth
        for i in range(count):
            for key, arr in layers[i % len(layers)].items():
                tensors[f"{group}.{i}.{key}"] = arr
    write_safetensors(out, tensors)
    print(f"wrote {len(tensors)} tensors ({sum(a.size for a in tensors.values()):,} values) to {out}")


class Profile:
    """`dcpt profile` on the config and weights: the median tracker step in ms."""

    def __init__(self, dcpt, config, weights):
        self.command = [dcpt, "profile", "--precision", "fp32", "--warmup", "1"]
        if config:
            self.command += ["--config", config]
        if weights:
            self.command += ["--weights", weights]

    def run(self, runs):
        out = subprocess.run(self.command + ["--runs", str(runs)], capture_output=True, text=True)
        if out.returncode != 0:
            sys.exit(f"{' '.join(self.command)} failed:\n{out.stderr}")
        m = re.search(r"tracker step .*: median ([0-9.]+) ms", out.stdout)
        if not m:
            sys.exit(f"no tracker step time in the output of dcpt profile:\n{out.stdout}")
        return float(m.group(1))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="the ONNX file dcpt export wrote")
    ap.add_argument("--inputs", help="safetensors with input.template and input.search")
    ap.add_argument("--outputs", help="safetensors dcpt forward wrote on the same inputs")
    ap.add_argument("--dcpt", help="our binary, to time `dcpt profile` beside ONNX Runtime")
    ap.add_argument("--config", help="config for dcpt profile")
    ap.add_argument("--weights", help="weights for dcpt profile")
    ap.add_argument("--runs", type=int, default=10, help="timed runs per round and runtime")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds")
    ap.add_argument("--threads", type=int, default=0, help="ONNX Runtime intra-op threads (default: all cores)")
    ap.add_argument("--make-weights", metavar="OUT", help="write paper-size weights (see above) and stop")
    ap.add_argument("--from", dest="source", help="the depth-2 reference weights, for --make-weights")
    ap.add_argument("--depth", type=int, default=12, help="layers, for --make-weights")
    args = ap.parse_args()

    if args.make_weights:
        if not args.source:
            sys.exit("--make-weights needs --from DEPTH2_WEIGHTS")
        make_weights(args.source, args.depth, args.make_weights)
        return
    for flag in ("model", "inputs", "outputs"):
        if not getattr(args, flag):
            sys.exit(f"--{flag} is required")

    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if args.threads:
        options.intra_op_num_threads = args.threads
    t0 = time.perf_counter()
    session = ort.InferenceSession(args.model, options, providers=["CPUExecutionProvider"])
    print(f"ONNX Runtime {ort.__version__}: session created in {time.perf_counter() - t0:.2f} s")

    inputs = read_safetensors(args.inputs)
    feed = {}
    for name in ("template", "search"):
        key = f"input.{name}"
        if key not in inputs:
            sys.exit(f"{args.inputs}: no tensor `{key}`")
        feed[name] = np.ascontiguousarray(inputs[key].astype(np.float32))
    ours = read_safetensors(args.outputs)
    got = dict(zip([o.name for o in session.get_outputs()], session.run(None, feed)))

    print(f"{'output':<14} {'shape':<16} {'max |diff|':>12} {'max |ours|':>12}")
    for name in OUTPUTS:
        key = f"output.{name}"
        if key not in ours:
            sys.exit(f"{args.outputs}: no tensor `{key}`")
        if name not in got:
            sys.exit(f"{args.model}: no output `{name}` (has {sorted(got)})")
        mine = ours[key].astype(np.float32)
        if got[name].shape != mine.shape:
            sys.exit(f"{name}: ONNX Runtime gives shape {got[name].shape}, ours {mine.shape}")
        diff = float(np.max(np.abs(got[name] - mine)))
        print(f"{name:<14} {str(list(mine.shape)):<16} {diff:>12.3e} {float(np.max(np.abs(mine))):>12.3e}")
    print("pred_boxes (cx, cy, w, h): ONNX Runtime", np.round(got["pred_boxes"].ravel(), 6).tolist(),
          "ours", np.round(ours["output.pred_boxes"].ravel(), 6).tolist())

    def ort_times(n):
        session.run(None, feed)  # warm-up
        out = []
        for _ in range(n):
            t = time.perf_counter()
            session.run(None, feed)
            out.append((time.perf_counter() - t) * 1e3)
        return out

    profile = Profile(args.dcpt, args.config, args.weights) if args.dcpt else None
    ort_ms, ours_ms = [], []
    for r in range(args.rounds):
        ort_ms += ort_times(args.runs)
        if profile:
            ours_ms.append(profile.run(args.runs))
        line = f"round {r + 1}: ONNX Runtime median {statistics.median(ort_ms):.1f} ms"
        if profile:
            line += f", dcpt profile step median {ours_ms[-1]:.1f} ms"
        print(line, flush=True)
    print(f"ONNX Runtime forward: median {statistics.median(ort_ms):.1f} ms over {len(ort_ms)} runs")
    if profile:
        print(f"ours (dcpt profile, fp32 tracker step): median of round medians {statistics.median(ours_ms):.1f} ms "
              f"over {args.rounds} rounds of {args.runs}")


if __name__ == "__main__":
    main()
