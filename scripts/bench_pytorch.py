#!/usr/bin/env python3
"""Forward latency of a plain-PyTorch model with the shapes of DCPT-B (SPEC.md §1-§4), for comparison
with our candle implementation on the same machine. Not part of CI.

The model here is written from the spec, not taken from the authors' code: a one-stream ViT-B (template
128 -> 64 tokens, search 256 -> 256 tokens), a darkness clue prompter (DCP) block and gates at every layer,
and the corner head. Weights are random; only the time matters.

    python3 scripts/bench_pytorch.py                       # fp32 eager and bf16 autocast, batch 1
    python3 scripts/bench_pytorch.py --ours target/release/deps/forward-<hash>
                                                           # also runs our bench binary, prints the ratio

With --ours, our binary runs beside this script in `--serve` mode (model built once) and the forwards are
interleaved one by one (PyTorch fp32, PyTorch bf16, ours, ...) so that every contender sees the same machine
load; each time is the median over all its runs. Each ratio is also given paired by turn (a turn is one run of
every contender in a row): the geometric mean of the turns' ratios with its 95% interval, which tells a ratio
target met from one that the load's swings leave unresolved. Before each timed run the script idles for --settle seconds
(0.2): the engines' worker threads spin after a run (ONNX Runtime's pool, OpenVINO's, our rayon pool) and
would otherwise run on the cores during the next contender's timing. Without it (AMD EPYC Zen 3, 2 cores)
every contender was slower and the one timed after ONNX Runtime int8 (OpenVINO) by 43%. Our binary is the executable that
`cargo bench -p dcpt-model --bench forward --no-run` prints (add `--features openblas` for that build).

With --onnx, the same model is exported to ONNX (opset 17, the TorchScript exporter) and also timed in the
engines users deploy with, in the same rounds (pip install onnx onnxruntime openvino):
  * ONNX Runtime fp32, and int8 dynamic (MatMul weights int8 per channel, activations quantised per run),
  * OpenVINO fp32 (INFERENCE_PRECISION_HINT f32), and bf16 where the CPU has AMX or AVX512_BF16 (the hint bf16).
An engine whose package is missing is skipped with a note.
"""

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class Attention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        w = (q @ k.transpose(-2, -1)) * self.scale
        w = w.softmax(dim=-1)
        return self.proj((w @ v).transpose(1, 2).reshape(b, n, d))


class Block(nn.Module):
    def __init__(self, dim, heads, mlp_ratio=4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.fc1 = nn.Linear(dim, dim * mlp_ratio)
        self.fc2 = nn.Linear(dim * mlp_ratio, dim)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class ConvBlock(nn.Module):
    """conv k x k (padding k//2, bias) -> PReLU with one shared slope."""

    def __init__(self, cin, cout, k):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2)
        self.act = nn.PReLU(num_parameters=1, init=0.25)

    def forward(self, x):
        return self.act(self.conv(x))


class DarknessClue(nn.Module):
    def __init__(self, c, sign):
        super().__init__()
        self.sign = sign
        self.encoder = ConvBlock(c, c // 2, 3)
        self.offset = ConvBlock(c // 2, c // 2, 3)
        self.decoder = ConvBlock(c // 2, c, 3)

    def forward(self, x):
        code = self.encoder(x)
        return self.decoder(code + self.sign * self.offset(code))


class Fusion(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.fc0 = nn.Linear(c, c // 16, bias=False)
        self.fc2 = nn.Linear(c // 16, c, bias=False)
        self.out = ConvBlock(c, c, 1)

    def forward(self, x):
        y = torch.sigmoid(self.fc2(F.relu(self.fc0(x.mean(dim=(2, 3))))))
        return self.out(x * y[:, :, None, None] + x)


class Dcp(nn.Module):
    def __init__(self, dim, c):
        super().__init__()
        self.conv0 = nn.Conv2d(dim, c, 1)
        self.fusion = Fusion(c)
        self.emphasise = DarknessClue(c, 1.0)
        self.undermine = DarknessClue(c, -1.0)
        self.alpha = ConvBlock(c, c, 1)
        self.beta = ConvBlock(c, c, 1)
        self.emphasise_res = DarknessClue(c, 1.0)
        self.conv4 = nn.Conv2d(c, dim, 1)

    def forward(self, x):
        x = self.fusion(self.conv0(x))
        he = self.emphasise(x)
        hu = self.undermine(he)
        return self.conv4(self.beta(he) + self.emphasise_res(self.alpha(x) - hu))


def t2f(tokens):
    b, n, c = tokens.shape
    s = int(math.isqrt(n))
    return tokens.transpose(1, 2).reshape(b, c, s, s)


def f2t(fmap):
    b, c, h, w = fmap.shape
    return fmap.reshape(b, c, h * w).transpose(1, 2)


class CornerHead(nn.Module):
    def __init__(self, dim, ch, grid, image_size):
        super().__init__()

        def tower():
            widths = [dim, ch, ch // 2, ch // 4, ch // 8]
            layers = []
            for i in range(4):
                layers += [nn.Conv2d(widths[i], widths[i + 1], 3, padding=1), nn.BatchNorm2d(widths[i + 1]), nn.ReLU()]
            layers.append(nn.Conv2d(widths[4], 1, 1))
            return nn.Sequential(*layers)

        self.tl = tower()
        self.br = tower()
        stride = image_size / grid
        idx = torch.arange(grid * grid)
        self.register_buffer("cx", (idx % grid).float() * stride)
        self.register_buffer("cy", (idx // grid).float() * stride)
        self.image_size = image_size

    def soft_argmax(self, scores):
        p = scores.flatten(1).softmax(dim=1)
        return (p * self.cx).sum(1) / self.image_size, (p * self.cy).sum(1) / self.image_size

    def forward(self, fmap):
        x1, y1 = self.soft_argmax(self.tl(fmap))
        x2, y2 = self.soft_argmax(self.br(fmap))
        return torch.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1], dim=1)


class DcptLike(nn.Module):
    def __init__(self, dim=768, depth=12, heads=12, patch=16, template=128, search=256, head_ch=256, dcp_ch=64):
        super().__init__()
        self.lz = (template // patch) ** 2
        lx = (search // patch) ** 2
        self.patch_embed = nn.Conv2d(3, dim, patch, stride=patch)
        self.pos_z = nn.Parameter(torch.randn(1, self.lz, dim) * 0.02)
        self.pos_x = nn.Parameter(torch.randn(1, lx, dim) * 0.02)
        self.blocks = nn.ModuleList(Block(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.prompt_blocks = nn.ModuleList(Dcp(dim, dcp_ch) for _ in range(depth))
        self.prompt_norms = nn.ModuleList(nn.LayerNorm(dim, eps=1e-6) for _ in range(depth))
        self.prompt_gates = nn.Parameter(torch.full((depth - 1,), -10.0))
        self.feature_gates = nn.Parameter(torch.full((depth, lx), 10.0))
        self.head = CornerHead(dim, head_ch, search // patch, search)

    def forward(self, z, x):
        lz = self.lz
        z = f2t(self.patch_embed(z))
        x = f2t(self.patch_embed(x))
        p = f2t(self.prompt_blocks[0](t2f(self.prompt_norms[0](x))))
        p_prev = p
        x = x + torch.sigmoid(self.feature_gates[0])[None, :, None] * p
        h = torch.cat([z + self.pos_z, x + self.pos_x], dim=1)
        for i, block in enumerate(self.blocks):
            if i >= 1:
                hs = self.prompt_norms[i](h)[:, lz:]
                p = f2t(self.prompt_blocks[i](t2f(hs)))
                g = torch.sigmoid(self.prompt_gates[i - 1])
                p = (1 - g) * p + g * p_prev
                p_prev = p
                h = torch.cat([h[:, :lz], h[:, lz:] + torch.sigmoid(self.feature_gates[i])[None, :, None] * p], dim=1)
            h = block(h)
        h = self.norm(h)
        return self.head(t2f(h[:, lz:]).contiguous())


def time_runs(fn, runs):
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


class Ours:
    """Our bench binary in `--serve` mode: the model is built once, each request runs N forwards."""

    def __init__(self, command):
        # `--ours "BINARY --precision bf16"`: the binary and its own flags, split on spaces.
        self.proc = subprocess.Popen(command.split() + ["--serve"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)
        self._read()

    def _read(self):
        times = []
        for line in self.proc.stdout:
            line = line.strip()
            if line == "ready":
                return times
            m = re.match(r"^forward run ms ([0-9.]+)$", line)
            if m:
                times.append(float(m.group(1)) / 1e3)
        sys.exit(f"our bench binary stopped early (exit {self.proc.wait()})")

    def run(self, n):
        self.proc.stdin.write(f"{n}\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def cpu_flags():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    # Under scripts/as-cpu, whose CPUID mask /proc/cpuinfo does not show.
                    if os.environ.get("DCPT_AS_AVX2_CPU"):
                        keep = {"avx_vnni"} if os.environ["DCPT_AS_AVX2_CPU"] == "avx2-vnni" else set()
                        flags = {f for f in flags
                                 if f in keep or not f.startswith(("avx512", "amx", "avx_vnni"))}
                    elif os.environ.get("DCPT_AS_AVX512_CPU"):
                        kept = {"avx512f", "avx512dq", "avx512cd", "avx512bw", "avx512vl"}
                        if os.environ["DCPT_AS_AVX512_CPU"] == "avx512-vnni":
                            kept.add("avx512_vnni")
                        flags = {f for f in flags
                                 if f in kept or not f.startswith(("avx512", "amx", "avx_vnni"))}
                    return flags
    except OSError:
        pass
    return set()


def cpu_model():
    """The CPU's name from /proc/cpuinfo, and how this run sees it (results say what produced them)."""
    name = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    if os.environ.get("DCPT_AS_AVX2_CPU") == "avx2-vnni":
        name += (" as an AVX2 CPU with AVX-VNNI (scripts/as-cpu avx2-vnni: AVX-512, AVX512_BF16 and AMX hidden "
                 "from CPUID)")
    elif os.environ.get("DCPT_AS_AVX2_CPU"):
        name += " as an AVX2-only CPU (scripts/as-avx2-cpu: AVX-512, VNNI, AVX512_BF16 and AMX hidden from CPUID)"
    elif os.environ.get("DCPT_AS_AVX512_CPU") == "avx512-vnni":
        name += (" as an AVX-512 CPU with VNNI and without AVX512_BF16 (scripts/as-cpu avx512-vnni: AVX-VNNI, "
                 "AVX512_BF16, FP16, AMX, IFMA and VBMI hidden from CPUID)")
    elif os.environ.get("DCPT_AS_AVX512_CPU"):
        name += (" as a first AVX-512 CPU (scripts/as-cpu avx512: VNNI, AVX512_BF16, FP16, AMX, IFMA and VBMI "
                 "hidden from CPUID)")
    return name


def onnx_engines(model, z, x, threads, workdir):
    """Name -> zero-argument function running the exported model once, for each engine that is installed."""
    path = os.path.join(workdir, "dcpt_like.onnx")
    with torch.inference_mode():
        torch.onnx.export(model, (z, x), path, input_names=["template", "search"], output_names=["pred_boxes"],
                          opset_version=17, dynamo=False)
    feeds = {"template": z.numpy(), "search": x.numpy()}
    engines = {}
    try:
        import onnxruntime as ort
        from onnxruntime.quantization import QuantType, quantize_dynamic

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        int8_path = os.path.join(workdir, "dcpt_like.int8.onnx")
        quantize_dynamic(path, int8_path, op_types_to_quantize=["MatMul"], per_channel=True,
                         weight_type=QuantType.QInt8)
        for name, p in [(f"onnxruntime {ort.__version__} fp32", path),
                        (f"onnxruntime {ort.__version__} int8 dynamic", int8_path)]:
            sess = ort.InferenceSession(p, opts, providers=["CPUExecutionProvider"])
            engines[name] = (lambda sess=sess: sess.run(None, feeds))
    except ImportError:
        print("onnxruntime not installed: skipped (pip install onnxruntime)")
    try:
        import openvino as ov

        core = ov.Core()
        hints = [("fp32", "f32")]
        # bf16 where the CPU multiplies it natively: AMX, or AVX512_BF16 (Cooper Lake, Zen 4 and later).
        if {"amx_bf16", "avx512_bf16"} & cpu_flags():
            hints.append(("bf16", "bf16"))
        for label, hint in hints:
            config = {"INFERENCE_PRECISION_HINT": hint, "PERFORMANCE_HINT": "LATENCY"}
            if threads:
                config["INFERENCE_NUM_THREADS"] = threads
            compiled = core.compile_model(path, "CPU", config)
            request = compiled.create_infer_request()
            engines[f"openvino {ov.__version__.split('-')[0]} {label}"] = (
                lambda request=request: request.infer(feeds))
    except ImportError:
        print("openvino not installed: skipped (pip install openvino)")
    return engines


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (default: all cores)")
    ap.add_argument("--runs", type=int, default=10, help="timed runs per round and mode")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (with --ours)")
    ap.add_argument("--ours", action="append", default=[],
                    help="our forward bench binary, with its flags if any (\"BIN --precision bf16\"), timed in the "
                         "same rounds (repeat to compare builds or settings)")
    ap.add_argument("--settle", type=float, default=0.2,
                    help="seconds of idle before each timed run (default 0.2), so that the previous contender's "
                         "worker threads, which spin for a while after a run, have gone to sleep; 0 to compare "
                         "with runs made before this option")
    ap.add_argument("--no-bf16", action="store_true", help="skip the bf16 autocast timing")
    ap.add_argument("--onnx", action="store_true",
                    help="also time the model exported to ONNX in ONNX Runtime (fp32, int8 dynamic) and OpenVINO "
                         "(fp32, bf16 on CPUs with AMX or AVX512_BF16)")
    ap.add_argument("--samples", metavar="FILE",
                    help="also write every run's time, per contender in run order, as JSON (seconds; with the CPU "
                         "model and the command line), for other tools to read")
    args = ap.parse_args()
    if os.environ.get("DCPT_AS_AMX_CPU"):
        sys.exit("bench_pytorch.py: under scripts/as-amx-cpu the AMX tiles are emulated in software, so no timing "
                 "made here means anything; run it without the shim")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = DcptLike().eval()
    z = torch.randn(1, 3, 128, 128)
    x = torch.randn(1, 3, 256, 256)

    def fp32():
        with torch.inference_mode():
            model(z, x)

    def bf16():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            model(z, x)

    print(f"{cpu_model()}; torch {torch.__version__} (kernels: {torch.backends.cpu.get_cpu_capability()}), "
          f"{torch.get_num_threads()} threads, {sum(p.numel() for p in model.parameters()):,} parameters")
    modes = {"pytorch fp32": fp32} if args.no_bf16 else {"pytorch fp32": fp32, "pytorch bf16 autocast": bf16}
    workdir = tempfile.TemporaryDirectory()
    if args.onnx:
        modes.update(onnx_engines(model, z, x, args.threads, workdir.name))
    for fn in modes.values():
        time_runs(fn, 2)  # warm-up: allocator, oneDNN primitive caches
    samples = {name: [] for name in modes}
    ours = {}
    for i, path in enumerate(args.ours):
        name = f"ours {i + 1}" if len(args.ours) > 1 else "ours"
        print(f"{name}: {path}")
        ours[name] = Ours(path)
        samples[name] = []
    for r in range(args.rounds):
        # One run of each in turn, so that every contender sees the same machine load.
        for _ in range(args.runs):
            for name, fn in modes.items():
                time.sleep(args.settle)
                samples[name] += time_runs(fn, 1)
            for name, proc in ours.items():
                time.sleep(args.settle)
                samples[name] += proc.run(1)
        line = ", ".join(f"{n} {statistics.median(s) * 1e3:.1f} ms" for n, s in samples.items())
        print(f"after round {r + 1}: {line}", flush=True)
    for proc in ours.values():
        proc.close()
    if args.samples:
        record = {"cpu": cpu_model(), "argv": sys.argv, "seconds": samples}
        tmp = args.samples + ".tmp"
        with open(tmp, "w") as f:
            json.dump(record, f, indent=1)
        os.replace(tmp, args.samples)
    med = {n: statistics.median(s) for n, s in samples.items()}
    for name, m in med.items():
        print(f"{name:32s} median {m * 1e3:8.2f} ms over {len(samples[name])} runs")
    for o in ours:
        for name in modes:
            mean, lo, hi = paired_ratio(samples[o], samples[name])
            print(f"ratio {o} / {name}: {med[o] / med[name]:.3f} (paired by turn: {mean:.3f}, 95% "
                  f"[{lo:.3f}, {hi:.3f}] over {len(samples[o])} turns)")


def paired_ratio(ours, theirs):
    """The geometric mean of the per-turn ratios ours[i] / theirs[i] and its 95% interval (normal approximation
    on the log ratios). A turn is one run of every contender back to back, so the machine's load, which moves
    both, largely cancels in each ratio; the interval says whether a ratio target is met or unresolved."""
    logs = [math.log(a / b) for a, b in zip(ours, theirs)]
    mean = statistics.fmean(logs)
    half = 1.959964 * statistics.stdev(logs) / math.sqrt(len(logs)) if len(logs) > 1 else float("inf")
    return math.exp(mean), math.exp(mean - half), math.exp(mean + half)


if __name__ == "__main__":
    main()
