#!/usr/bin/env python3
"""How far a tracker's benchmark scores move under perturbations of bf16 size, in exact fp32 arithmetic.

Issue 14 asks that the tiny model's success and precision in bf16 stay within 0.5 points of fp32 on the
quickstart benchmark. This script measures what that criterion can resolve: it scores the same weights

  - in fp32 and in bf16 (`dcpt eval --precision`),
  - in fp32 with every weight rounded to bf16 (what any bf16 path does to the weights, without its
    arithmetic),
  - in fp32 and in bf16 with every weight multiplied by (1 + e), e uniform in (-2^-9, 2^-9) (at most one
    bf16 rounding, half of one on average), once per seed,

and prints each tracker's success / precision per run, the spread of the perturbed fp32 runs and the paired
bf16 − fp32 differences over the seeds. If the perturbed fp32 runs move by more than 0.5 points, no bf16
implementation can be judged by the criterion on this benchmark; the paired differences say whether bf16
shifts the scores beyond that noise (their mean against its standard error).

    python3 scripts/precision_sensitivity.py --dcpt target/release/dcpt --config quickstart/configs/tiny.toml \
        --tracker DCPT=quickstart/runs/prompt/weights.safetensors \
        --tracker Base=quickstart/runs/foundation/weights.safetensors,quickstart/runs/foundation/config.toml \
        --bench night=quickstart/data/uavdark135-night --bench day=quickstart/data/uavdark135-day --seeds 8

Needs numpy. Not part of CI.
"""

import argparse
import json
import os
import statistics
import struct
import subprocess
import sys

import numpy as np

from precision_shift import per_sequence


def read_safetensors(path):
    with open(path, "rb") as f:
        blob = f.read()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8 : 8 + n])
    return blob[: 8 + n], header, bytearray(blob[8 + n :])


def perturbed_copy(src, dst, mode, seed):
    """Writes `src` with its F32 tensors changed by `mode` ("bf16" rounding or "noise" with `seed`)."""
    prefix, header, data = read_safetensors(src)
    rng = np.random.default_rng(seed)
    for name, info in header.items():
        if name == "__metadata__" or info["dtype"] != "F32":
            continue
        start, end = info["data_offsets"]
        values = np.frombuffer(bytes(data[start:end]), dtype=np.float32)
        if mode == "bf16":
            bits = values.view(np.uint32).astype(np.uint64)
            bits = ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16) << 16  # round to nearest even
            values = bits.astype(np.uint32).view(np.float32)
        else:
            scale = rng.uniform(-(2.0**-9), 2.0**-9, size=values.shape)
            values = (values * (1.0 + scale)).astype(np.float32)
        data[start:end] = values.tobytes()
    tmp = dst + ".tmp"
    with open(tmp, "wb") as f:
        f.write(prefix + bytes(data))
    os.replace(tmp, dst)


def evaluate(args, config, bench_root, weights, name, out, precision):
    cmd = [
        args.dcpt, "eval", "--bench", args.bench_kind, "--data-root", bench_root, "--weights", weights,
        "--config", config, "--name", name, "--out", out, "--precision", precision, "--retrack", "-q",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    scores = per_sequence(out, name).values()
    return statistics.mean(s for s, _ in scores), statistics.mean(p for _, p in scores)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dcpt", required=True, help="the dcpt binary (release)")
    p.add_argument("--config", required=True, help="the model/tracker config of trackers that name none")
    p.add_argument(
        "--tracker", action="append", required=True, help="NAME=weights.safetensors[,config.toml]"
    )
    p.add_argument("--bench", action="append", required=True, help="LABEL=benchmark root")
    p.add_argument("--bench-kind", default="uavdark135")
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--work", default="precision-sensitivity", help="folder for weights copies and results")
    args = p.parse_args()
    os.makedirs(args.work, exist_ok=True)

    for tracker in args.tracker:
        name, weights = tracker.split("=", 1)
        weights, _, config = weights.partition(",")
        config = config or args.config
        runs = [("fp32", weights, "fp32"), ("bf16", weights, "bf16")]
        rounded = os.path.join(args.work, f"{name}-bf16-rounded.safetensors")
        perturbed_copy(weights, rounded, "bf16", 0)
        runs.append(("fp32, weights rounded to bf16", rounded, "fp32"))
        for seed in range(1, args.seeds + 1):
            noisy = os.path.join(args.work, f"{name}-noise{seed}.safetensors")
            perturbed_copy(weights, noisy, "noise", seed)
            for precision in ("fp32", "bf16"):
                runs.append((f"{precision}, weights x (1 + U(-2^-9, 2^-9)), seed {seed}", noisy, precision))

        for bench in args.bench:
            label, root = bench.split("=", 1)
            print(f"\n{name}, {label} ({root}): success / precision")
            noise = {"fp32": [], "bf16": []}
            for i, (what, w, precision) in enumerate(runs):
                s, pr = evaluate(args, config, root, w, f"{name}-{i}", os.path.join(args.work, label), precision)
                print(f"  {s:6.2f} / {pr:6.2f}  {what}", flush=True)
                if "seed" in what:
                    noise[precision].append((s, pr))
            if args.seeds > 1:
                for precision, runs_p in noise.items():
                    ss, ps = [s for s, _ in runs_p], [pr for _, pr in runs_p]
                    print(
                        f"  perturbed {precision}: success {statistics.mean(ss):.2f} ± {statistics.stdev(ss):.2f} "
                        f"(range {min(ss):.2f}–{max(ss):.2f}), precision {statistics.mean(ps):.2f} ± "
                        f"{statistics.stdev(ps):.2f} (range {min(ps):.2f}–{max(ps):.2f})"
                    )
                for k, what in ((0, "success"), (1, "precision")):
                    d = [b[k] - f[k] for f, b in zip(noise["fp32"], noise["bf16"])]
                    se = statistics.stdev(d) / len(d) ** 0.5
                    print(
                        f"  paired bf16 - fp32 {what}: {statistics.mean(d):+.2f} ± {se:.2f} (standard error; "
                        f"per seed {' '.join(f'{x:+.1f}' for x in d)})"
                    )


if __name__ == "__main__":
    main()
