#!/usr/bin/env python3
"""Does bf16 (or int8) shift a tracker's scores, measured on enough sequences to tell? A paired test per sequence.

Issue 14 gates `--precision auto` on bf16 staying within 0.5 points of fp32 on the quickstart benchmark. On
its 10 sequences one comparison cannot resolve that (see `precision_sensitivity.py`): a perturbation of bf16
size flips whole sequences between tracked and lost. This script asks the question on as many unseen scenes
of the same generator as it takes:

  - it generates, per --seed, a night benchmark and the same scenes by day (`dcpt data synth --format
    uavdark135`, the quickstart's frame count, seeds the quickstart does not train on),
  - tracks each of them with each tracker in fp32 and in bf16 (`dcpt eval --precision`, both at once; the other
    format is --precision: bf16, int8 or int8-bf16),
  - and prints, per tracker and benchmark, both runs' success and precision and the paired bf16 − fp32
    difference over the sequences of all seeds: its mean, standard error and 95% interval (normal
    approximation: meant for hundreds of sequences or more), and what the interval says
    of the ±--criterion-point criterion (0.5 for bf16, issue 14; issue 22 asks ±1.0 of int8): "within" (the whole interval inside), "outside" (the whole interval
    outside) or "unresolved" (more sequences needed).

Runs resume: a benchmark folder that exists is used as it is, and finished evaluations are reused (`dcpt
eval` tracks only what is missing), so another --seed adds sequences to a finished run at the cost of the
new ones. Every run's scores stay
under --work.

    python3 scripts/precision_shift.py --dcpt target/release/dcpt --config quickstart/configs/tiny.toml \\
        --tracker DCPT=quickstart/runs/prompt/weights.safetensors \\
        --tracker Base=quickstart/runs/foundation/weights.safetensors,quickstart/runs/foundation/config.toml \\
        --sequences 2000 --seed 77004 --seed 88004

Not part of CI.
"""

import argparse
import json
import math
import os
import statistics
import subprocess
import sys

CRITERION = 0.5  # points, the default of --criterion
Z95 = 1.959964


def generate(args, root, night, seed):
    if os.path.isdir(os.path.join(root, "anno")):
        return  # generated before (its sequence count is printed with the results)
    cmd = [args.dcpt, "data", "synth", "--format", "uavdark135", "--out", root, "--sequences",
           str(args.sequences), "--frames", str(args.frames), "--seed", str(seed), "--quiet"]
    if night:
        cmd.append("--night")
    print(f"generating {root} ({args.sequences} sequences of {args.frames} frames)", flush=True)
    subprocess.run(cmd, check=True)


def start_eval(config, dcpt, root, weights, name, out, precision):
    cmd = [dcpt, "eval", "--bench", "uavdark135", "--data-root", root, "--weights", weights,
           "--config", config, "--name", name, "--out", out, "--precision", precision, "-q"]
    log = open(os.path.join(out, f"{name}.log"), "w")
    return cmd, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log


def per_sequence(out, name):
    with open(os.path.join(out, name, "scores.json")) as f:
        sequences = json.load(f)["sequences"]
    return {seq: (s[name]["success_auc"], s[name]["precision_20px"]) for seq, s in sequences.items()}


def verdict(low, high, criterion):
    if -criterion <= low and high <= criterion:
        return "within"
    if high < -criterion or low > criterion:
        return "outside"
    return "unresolved"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dcpt", required=True, help="the dcpt binary (release)")
    p.add_argument("--config", required=True, help="the model/tracker config of trackers that name none")
    p.add_argument("--tracker", action="append", required=True, help="NAME=weights.safetensors[,config.toml]")
    p.add_argument("--sequences", type=int, default=2000, help="sequences per seed, where one is generated")
    p.add_argument("--frames", type=int, default=80, help="frames per sequence (the quickstart's: 80)")
    p.add_argument(
        "--seed", type=int, action="append",
        help="generator seed, one benchmark each, pooled (default: 77004; not a seed the quickstart trains on)",
    )
    p.add_argument("--bench", action="append", choices=["night", "day"], help="default: both")
    p.add_argument("--work", default="precision-shift", help="folder for the benchmarks and the results")
    p.add_argument("--precision", default="bf16", choices=["bf16", "int8", "int8-bf16"], help="the format compared with fp32")
    p.add_argument("--criterion", type=float, default=CRITERION, help="points either side of 0 (default 0.5)")
    args = p.parse_args()
    benches = args.bench or ["night", "day"]
    seeds = args.seed or [77004]
    os.makedirs(args.work, exist_ok=True)
    folder = lambda bench, seed: f"{bench}-seed{seed}"

    for seed in seeds:
        for bench in benches:
            generate(args, os.path.join(args.work, folder(bench, seed)), bench == "night", seed)

    for tracker in args.tracker:
        name, weights = tracker.split("=", 1)
        weights, _, config = weights.partition(",")
        config = config or args.config
        for bench in benches:
            other = args.precision
            fp32, bf16 = {}, {}
            for seed in seeds:
                root = os.path.join(args.work, folder(bench, seed))
                out = os.path.join(args.work, "results", folder(bench, seed))
                os.makedirs(out, exist_ok=True)
                runs = [
                    start_eval(config, args.dcpt, root, weights, f"{name}-{pr}", out, pr) for pr in ("fp32", other)
                ]
                for cmd, proc, log in runs:
                    if proc.wait() != 0:
                        sys.exit(f"{' '.join(cmd)} failed; its output: {log.name}")
                    log.close()
                seed_fp32, seed_bf16 = per_sequence(out, f"{name}-fp32"), per_sequence(out, f"{name}-{other}")
                if seed_fp32.keys() != seed_bf16.keys():
                    sys.exit(f"{out}: the fp32 and {other} runs scored different sequences")
                fp32.update({(seed, k): v for k, v in seed_fp32.items()})
                bf16.update({(seed, k): v for k, v in seed_bf16.items()})
            n = len(fp32)
            if n < 2:
                sys.exit(f"{name}, {bench}: {n} sequence(s) scored; a standard error needs at least 2")
            counts = ", ".join(f"{sum(1 for s, _ in fp32 if s == seed)} of seed {seed}" for seed in seeds)
            print(f"\n{name}, {bench} ({n} sequences: {counts})")
            for k, measure in ((0, "success"), (1, "precision")):
                mean32 = statistics.mean(v[k] for v in fp32.values())
                mean16 = statistics.mean(v[k] for v in bf16.values())
                d = [bf16[s][k] - fp32[s][k] for s in fp32]
                mean, se = statistics.mean(d), statistics.stdev(d) / math.sqrt(n)
                low, high = mean - Z95 * se, mean + Z95 * se
                changed = sum(abs(x) > 1e-9 for x in d)
                print(
                    f"  {measure:9}: fp32 {mean32:6.2f}, {other} {mean16:6.2f}; "
                    f"paired {other} - fp32 {mean:+.2f} ± {se:.2f} (s.e.), 95% [{low:+.2f}, {high:+.2f}]: "
                    f"{verdict(low, high, args.criterion)} ±{args.criterion}; "
                    f"{changed} of {n} sequences changed, per-sequence sd {statistics.stdev(d):.2f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
