// An LD_PRELOAD shim that changes the CPU this process (and what it starts) sees, in one of five modes chosen by
// DCPT_SHIM_MODE. Use it through `scripts/as-cpu` (`scripts/as-avx2-cpu` and `scripts/as-amx-cpu` are two of
// its modes).
//
// * `avx2`: an AVX2 CPU. The CPUID bits of the AVX-512 family, VNNI (both encodings), AVX512_BF16, AVX-512
//   FP16 and AMX read as absent. Everything that picks its kernels from CPUID then takes its AVX2 ones: dcpt and
//   the `gemm` crate inside it, ONNX Runtime's MLAS, OpenVINO and oneDNN, PyTorch. So one AVX-512 machine can
//   time every engine side by side as an AVX2-only CPU (an AMD Zen 3, an Intel before Ice Lake) runs them,
//   which `DCPT_CPU=avx2` alone cannot do: it caps only dcpt's own routines.
// * `avx2-vnni`: the same with AVX-VNNI kept (an Intel Alder Lake and later client CPUs: AVX2 and `vpdpbusd` in
//   its VEX form, no AVX-512).
// * `avx512`: an AVX-512 CPU of the first generation (an Intel Skylake-SP or -X): AVX-512 F, DQ, CD, BW and VL
//   kept, everything the `avx2` mode hides beyond them hidden (VNNI in both encodings, AVX512_BF16, FP16, AMX,
//   IFMA, VBMI). dcpt then runs its avx512 tier with the AVX-512BW int8 form and no bf16 unit.
// * `avx512-vnni`: the same with AVX512_VNNI kept (an Intel Cascade Lake): the avx512 tier with the VNNI int8
//   form and no bf16 unit.
// * `amx`: an AVX-512 CPU with AMX (AMX-TILE, AMX-BF16, AMX-INT8), the tiles emulated in software, so that
//   dcpt's AMX code runs, and is tested, on a machine without them. CPUID reports the three bits; Linux's
//   permission request for the tile state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA)` through libc's
//   `syscall`) is answered yes; each tile instruction raises SIGILL on this CPU, and the handler carries it out
//   on a per-thread copy of the tile registers and steps over it. Emulated: LDTILECFG, STTILECFG, TILERELEASE,
//   TILEZERO, TILELOADD(T1), TILESTORED, TDPBF16PS and TDPB{SS,SU,US,UU}D, as the Intel SDM defines them
//   (TDPBF16PS: bf16 inputs that are denormal read as zero, each product added to its fp32 lane in turn
//   rounded to nearest even, denormal results flushed to zero; the integer forms wrap in 32 bits). One
//   instruction costs microseconds, so this is for correctness, never for timing. XGETBV still says the OS
//   holds no tile state: programs that check it (std's `is_x86_feature_detected!`, oneDNN, PyTorch) see no AMX.
//   The real CPU must have AVX-512 F, DQ, CD, BW and VL (dcpt's amx tier uses them beside the tiles).
//
// How: Linux's CPUID faulting (`arch_prctl(ARCH_SET_CPUID, 0)`, the `cpuid_fault` flag in /proc/cpuinfo) makes
// every CPUID instruction of the thread raise SIGSEGV; the handler runs the real CPUID with faulting lifted,
// changes the bits, writes the registers and steps over the instruction. The setting is inherited by threads
// and forks and reset by exec, where LD_PRELOAD sets it again. A program's own SIGSEGV and SIGILL handlers
// (rustc installs one for SIGSEGV, for its backtraces) are taken over here: `sigaction` and `signal` record
// them, and every fault that is not a CPUID (or an emulated tile instruction) goes on to them. What this does
// not change: the core (timings are of this machine's core, not of another CPU), the cache sizes in sysfs
// (`as-avx2-cpu --zen3-caches` changes those), XGETBV's state bits, and what glibc chose before this ran (its
// memcpy stays the AVX-512 one).

#define _GNU_SOURCE
#include <asm/prctl.h>
#include <cpuid.h>
#include <dlfcn.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#ifndef ARCH_SET_CPUID
#define ARCH_SET_CPUID 0x1012
#endif
#ifndef ARCH_GET_XCOMP_PERM
#define ARCH_GET_XCOMP_PERM 0x1022
#endif
#ifndef ARCH_REQ_XCOMP_PERM
#define ARCH_REQ_XCOMP_PERM 0x1023
#endif
#define XFEATURE_XTILECFG 17
#define XFEATURE_XTILEDATA 18

#define BIT(n) (1u << (n))

enum mode { MODE_AVX2, MODE_AVX2_VNNI, MODE_AVX512, MODE_AVX512_VNNI, MODE_AMX };
static enum mode mode;

// Leaf 7, subleaf 0. EBX: AVX512F, DQ, IFMA, PF, ER, CD, BW, VL.
static const unsigned LEAF7_EBX = BIT(16) | BIT(17) | BIT(21) | BIT(26) | BIT(27) | BIT(28) | BIT(30) | BIT(31);
// ECX: AVX512_VBMI, AVX512_VBMI2, AVX512_VNNI, AVX512_BITALG, AVX512_VPOPCNTDQ.
static const unsigned LEAF7_ECX = BIT(1) | BIT(6) | BIT(11) | BIT(12) | BIT(14);
// EDX: AVX512_4VNNIW, AVX512_4FMAPS, AVX512_VP2INTERSECT, AMX-BF16, AVX512_FP16, AMX-TILE, AMX-INT8.
static const unsigned LEAF7_EDX = BIT(2) | BIT(3) | BIT(8) | BIT(22) | BIT(23) | BIT(24) | BIT(25);
// Leaf 7, subleaf 1. EAX: AVX-VNNI, AVX512_BF16, AMX-FP16, AVX-IFMA.
static const unsigned LEAF7_1_EAX = BIT(4) | BIT(5) | BIT(21) | BIT(23);
// EDX: AVX-VNNI-INT8, AVX-NE-CONVERT, AMX-COMPLEX, AVX-VNNI-INT16, AVX10.
static const unsigned LEAF7_1_EDX = BIT(4) | BIT(5) | BIT(8) | BIT(10) | BIT(19);
// What the `avx512` modes keep of leaf 7's EBX: AVX512F, DQ, CD, BW, VL (Skylake-SP's AVX-512), and what
// `avx512-vnni` keeps of its ECX: AVX512_VNNI (Cascade Lake's addition).
static const unsigned SKYLAKE_EBX = BIT(16) | BIT(17) | BIT(28) | BIT(30) | BIT(31);
static const unsigned CASCADE_LAKE_ECX = BIT(11);
// What `avx2-vnni` keeps of leaf 7, subleaf 1's EAX: AVX-VNNI (an Intel Alder Lake's addition to AVX2).
static const unsigned AVX_VNNI_EAX = BIT(4);
// What `amx` mode adds to leaf 7, subleaf 0, EDX: AMX-BF16, AMX-TILE, AMX-INT8.
static const unsigned AMX_EDX = BIT(22) | BIT(24) | BIT(25);

typedef long (*syscall_fn)(long, ...);

static syscall_fn real_syscall(void) {
    static syscall_fn real;
    if (!real) {
        real = (syscall_fn)dlsym(RTLD_NEXT, "syscall");
    }
    return real;
}

static void cpuid_real(unsigned leaf, unsigned sub, unsigned r[4]) {
    // Faulting off for the real instruction, then on again.
    real_syscall()(SYS_arch_prctl, ARCH_SET_CPUID, 1);
    __cpuid_count(leaf, sub, r[0], r[1], r[2], r[3]);
    real_syscall()(SYS_arch_prctl, ARCH_SET_CPUID, 0);
}

static void cpuid_shown(unsigned leaf, unsigned sub, unsigned r[4]) {
    cpuid_real(leaf, sub, r);
    if (mode == MODE_AMX) {
        if (leaf == 7 && sub == 0) {
            r[3] |= AMX_EDX;
        }
        return;
    }
    if (leaf == 7 && sub == 0) {
        r[1] &= mode == MODE_AVX2 || mode == MODE_AVX2_VNNI ? ~LEAF7_EBX : ~(LEAF7_EBX & ~SKYLAKE_EBX);
        r[2] &= mode == MODE_AVX512_VNNI ? ~(LEAF7_ECX & ~CASCADE_LAKE_ECX) : ~LEAF7_ECX;
        r[3] &= ~LEAF7_EDX;
    } else if (leaf == 7 && sub == 1) {
        r[0] &= mode == MODE_AVX2_VNNI ? ~(LEAF7_1_EAX & ~AVX_VNNI_EAX) : ~LEAF7_1_EAX;
        r[3] &= ~LEAF7_1_EDX;
    } else if (leaf == 0x24) {
        // The AVX10 leaf: nothing to report without its bit.
        r[0] = r[1] = r[2] = r[3] = 0;
    }
}

// --- The tile emulation (`amx` mode) ---

// One thread's tile registers and configuration (palette 1: 8 tiles of up to 16 rows of 64 bytes).
struct tiles {
    int configured;
    uint8_t cfg[64];
    uint16_t colsb[8];
    uint8_t rows[8];
    uint8_t data[8][16][64];
};
static __thread struct tiles tiles __attribute__((tls_model("initial-exec")));

static const int GREG_OF[16] = {REG_RAX, REG_RCX, REG_RDX, REG_RBX, REG_RSP, REG_RBP, REG_RSI, REG_RDI,
                                REG_R8,  REG_R9,  REG_R10, REG_R11, REG_R12, REG_R13, REG_R14, REG_R15};

// A decoded VEX-encoded tile instruction: map 0F38, W0, L0 (checked by the caller).
struct insn {
    unsigned pp, opcode, mod, reg, rm, vvvv, len;
    int has_mem;
    uintptr_t addr;   // the memory operand's base + displacement
    uintptr_t stride; // its index · 2^scale (0 without an index)
};

// Decodes the C4 form at `ip`; 0 where it is not a tile instruction this emulates.
static int decode(const uint8_t *ip, const greg_t *g, struct insn *d) {
    if (ip[0] != 0xc4) {
        return 0;
    }
    unsigned r = !(ip[1] & 0x80), x = !(ip[1] & 0x40), b = !(ip[1] & 0x20);
    if ((ip[1] & 0x1f) != 2 || (ip[2] & 0x80) || (ip[2] & 0x04)) {
        return 0; // not map 0F38, or W1, or L1
    }
    d->vvvv = (~ip[2] >> 3) & 15;
    d->pp = ip[2] & 3;
    d->opcode = ip[3];
    if (d->opcode != 0x49 && d->opcode != 0x4b && d->opcode != 0x5c && d->opcode != 0x5e) {
        return 0;
    }
    unsigned modrm = ip[4];
    d->mod = modrm >> 6;
    d->reg = ((modrm >> 3) & 7) | (r << 3);
    d->rm = (modrm & 7) | (b << 3);
    d->len = 5;
    d->has_mem = d->mod != 3;
    d->addr = d->stride = 0;
    if (!d->has_mem) {
        return 1;
    }
    unsigned base;
    int no_base = 0;
    if ((modrm & 7) == 4) {
        unsigned sib = ip[5];
        d->len++;
        unsigned index = ((sib >> 3) & 7) | (x << 3);
        base = (sib & 7) | (b << 3);
        if (index != 4) {
            d->stride = (uintptr_t)g[GREG_OF[index]] << (sib >> 6);
        }
        if ((sib & 7) == 5 && d->mod == 0) {
            no_base = 1;
        }
    } else {
        base = d->rm;
        if ((modrm & 7) == 5 && d->mod == 0) {
            // RIP-relative: disp32 from the end of the instruction.
            int32_t disp;
            memcpy(&disp, ip + d->len, 4);
            d->len += 4;
            d->addr = (uintptr_t)(ip + d->len) + (intptr_t)disp;
            return 1;
        }
    }
    if (d->mod == 1) {
        d->addr = (uintptr_t)(intptr_t)(int8_t)ip[d->len];
        d->len += 1;
    } else if (d->mod == 2 || no_base) {
        int32_t disp;
        memcpy(&disp, ip + d->len, 4);
        d->addr = (uintptr_t)(intptr_t)disp;
        d->len += 4;
    }
    if (!no_base) {
        d->addr += (uintptr_t)g[GREG_OF[base]];
    }
    return 1;
}

static void tiles_release(void) {
    memset(&tiles, 0, sizeof tiles);
}

// LDTILECFG: palette 0 releases the tiles, palette 1 sets each tile's rows and bytes per row (zeroing them).
static int tiles_configure(const uint8_t *cfg) {
    if (cfg[0] == 0) {
        tiles_release();
        return 1;
    }
    if (cfg[0] != 1) {
        return 0;
    }
    // Checked before anything changes (and small: a signal handler may run on a small alternate stack).
    uint16_t colsb[8];
    for (int t = 0; t < 8; t++) {
        memcpy(&colsb[t], cfg + 16 + 2 * t, 2);
        if (colsb[t] > 64 || cfg[48 + t] > 16 || (colsb[t] == 0) != (cfg[48 + t] == 0)) {
            return 0;
        }
    }
    tiles_release();
    memcpy(tiles.cfg, cfg, 64);
    memcpy(tiles.colsb, colsb, sizeof colsb);
    memcpy(tiles.rows, cfg + 48, 8);
    tiles.configured = 1;
    return 1;
}

static float bf16_in(const uint8_t *p) {
    uint32_t bits = (uint32_t)(p[0] | (p[1] << 8)) << 16;
    if ((bits & 0x7f800000u) == 0) {
        bits &= 0x80000000u; // denormal inputs read as zero
    }
    float f;
    memcpy(&f, &bits, 4);
    return f;
}

static float flush_denormal(float f) {
    uint32_t bits;
    memcpy(&bits, &f, 4);
    if ((bits & 0x7f800000u) == 0) {
        bits &= 0x80000000u;
    }
    memcpy(&f, &bits, 4);
    return f;
}

// Rows and bytes past a tile's configured shape read as zero; a result zeroes them.
static void zero_past(int t) {
    for (int m = 0; m < 16; m++) {
        unsigned from = m < tiles.rows[t] ? tiles.colsb[t] : 0;
        memset(&tiles.data[t][m][from], 0, 64 - from);
    }
}

// TDPBF16PS dst += src1 · src2: src1 is rows × K pairs of bf16, src2 K rows × N pairs.
static void tdpbf16ps(int dst, int a, int b) {
    unsigned rows = tiles.rows[dst], n_count = tiles.colsb[dst] / 4, k_count = tiles.colsb[a] / 4;
    for (unsigned m = 0; m < rows; m++) {
        float acc[16];
        memcpy(acc, tiles.data[dst][m], 64);
        for (unsigned k = 0; k < k_count; k++) {
            float a0 = bf16_in(&tiles.data[a][m][4 * k]), a1 = bf16_in(&tiles.data[a][m][4 * k + 2]);
            for (unsigned n = 0; n < n_count; n++) {
                float b0 = bf16_in(&tiles.data[b][k][4 * n]), b1 = bf16_in(&tiles.data[b][k][4 * n + 2]);
                // Each product is exact in fp32 (8-bit significands); each addition rounds.
                float s = flush_denormal(acc[n] + a0 * b0);
                acc[n] = flush_denormal(s + a1 * b1);
            }
        }
        memcpy(tiles.data[dst][m], acc, 4 * n_count);
    }
    zero_past(dst);
}

// TDPB[SU][SU]D dst += src1 · src2 on bytes: each i32 lane adds the four products of a dword of each.
static void tdpb_d(int dst, int a, int b, int a_signed, int b_signed) {
    unsigned rows = tiles.rows[dst], n_count = tiles.colsb[dst] / 4, k_count = tiles.colsb[a] / 4;
    for (unsigned m = 0; m < rows; m++) {
        uint32_t acc[16];
        memcpy(acc, tiles.data[dst][m], 64);
        for (unsigned k = 0; k < k_count; k++) {
            const uint8_t *av = &tiles.data[a][m][4 * k];
            for (unsigned n = 0; n < n_count; n++) {
                const uint8_t *bv = &tiles.data[b][k][4 * n];
                int32_t sum = 0;
                for (int i = 0; i < 4; i++) {
                    int32_t x = a_signed ? (int8_t)av[i] : av[i];
                    int32_t y = b_signed ? (int8_t)bv[i] : bv[i];
                    sum += x * y;
                }
                acc[n] += (uint32_t)sum;
            }
        }
        memcpy(tiles.data[dst][m], acc, 4 * n_count);
    }
    zero_past(dst);
}

// Carries out the tile instruction at `ip`; 0 where it is none this emulates or is invalid in this state (the
// program's SIGILL handling then applies, as on a CPU that refuses it).
static int emulate(greg_t *g) {
    const uint8_t *ip = (const uint8_t *)g[REG_RIP];
    struct insn d;
    if (!decode(ip, g, &d)) {
        return 0;
    }
    const unsigned NP = 0, P66 = 1, PF3 = 2, PF2 = 3;
    int t = d.reg & 15;
    switch (d.opcode) {
    case 0x49:
        if (d.pp == NP && !d.has_mem && ip[4] == 0xc0) {
            tiles_release();
        } else if (d.pp == NP && d.has_mem && (d.reg & 7) == 0) {
            if (!tiles_configure((const uint8_t *)d.addr)) {
                return 0;
            }
        } else if (d.pp == P66 && d.has_mem && (d.reg & 7) == 0) {
            if (tiles.configured) {
                memcpy((void *)d.addr, tiles.cfg, 64);
            } else {
                memset((void *)d.addr, 0, 64);
            }
        } else if (d.pp == PF2 && !d.has_mem && (d.rm & 7) == 0) {
            if (!tiles.configured || t > 7) {
                return 0;
            }
            memset(tiles.data[t], 0, sizeof tiles.data[t]);
        } else {
            return 0;
        }
        break;
    case 0x4b:
        // TILELOADD (F2), TILELOADDT1 (66), TILESTORED (F3): rows at base + disp + row · stride.
        if (!d.has_mem || !tiles.configured || t > 7 || (ip[4] & 7) != 4) {
            return 0;
        }
        if (d.pp == PF2 || d.pp == P66) {
            for (unsigned m = 0; m < tiles.rows[t]; m++) {
                memcpy(tiles.data[t][m], (const void *)(d.addr + m * d.stride), tiles.colsb[t]);
            }
            zero_past(t);
        } else if (d.pp == PF3) {
            for (unsigned m = 0; m < tiles.rows[t]; m++) {
                memcpy((void *)(d.addr + m * d.stride), tiles.data[t][m], tiles.colsb[t]);
            }
        } else {
            return 0;
        }
        break;
    case 0x5c:
    case 0x5e: {
        int a = d.rm, b = d.vvvv;
        if (d.has_mem || !tiles.configured || t > 7 || a > 7 || b > 7 || t == a || t == b || a == b) {
            return 0;
        }
        // The shapes must agree: dst rows = src1 rows, src1 K (bytes / 4) = src2 rows, dst bytes = src2 bytes.
        if (tiles.rows[t] != tiles.rows[a] || tiles.colsb[a] / 4 != tiles.rows[b] ||
            tiles.colsb[t] != tiles.colsb[b]) {
            return 0;
        }
        if (d.opcode == 0x5c && d.pp == PF3) {
            tdpbf16ps(t, a, b);
        } else if (d.opcode == 0x5e) {
            // F2: SS, F3: SU, 66: US, NP: UU (first letter src1, second src2).
            tdpb_d(t, a, b, d.pp == PF2 || d.pp == PF3, d.pp == PF2 || d.pp == P66);
        } else {
            return 0;
        }
        break;
    }
    default:
        return 0;
    }
    g[REG_RIP] += d.len;
    return 1;
}

// --- Signals ---

typedef int (*sigaction_fn)(int, const struct sigaction *, struct sigaction *);

static sigaction_fn real_sigaction(void) {
    static sigaction_fn real;
    if (!real) {
        real = (sigaction_fn)dlsym(RTLD_NEXT, "sigaction");
    }
    return real;
}

// The program's SIGSEGV and SIGILL dispositions (SIG_DFL until it sets them), and whether this shim's handlers
// are in place.
static struct sigaction program_segv, program_ill;
static int installed;

static struct sigaction *program_handler(int sig) {
    if (!installed) {
        return NULL;
    }
    if (sig == SIGSEGV) {
        return &program_segv;
    }
    if (sig == SIGILL && mode == MODE_AMX) {
        return &program_ill;
    }
    return NULL;
}

// A signal this shim does not handle: the program's handler, or the default action.
static void pass_on(int sig, siginfo_t *info, void *context, const struct sigaction *program) {
    if (program->sa_flags & SA_SIGINFO) {
        program->sa_sigaction(sig, info, context);
    } else if (program->sa_handler != SIG_DFL && program->sa_handler != SIG_IGN) {
        program->sa_handler(sig);
    } else {
        struct sigaction dfl = {0};
        dfl.sa_handler = SIG_DFL;
        real_sigaction()(sig, &dfl, NULL);
        // A fault comes back when the instruction runs again; a signal sent by kill or raise does not.
        if (info->si_code <= 0) {
            raise(sig);
        }
    }
}

static void on_segv(int sig, siginfo_t *info, void *context) {
    ucontext_t *uc = context;
    greg_t *g = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)g[REG_RIP];
    if (ip[0] == 0x0f && ip[1] == 0xa2) {
        unsigned r[4];
        cpuid_shown((unsigned)g[REG_RAX], (unsigned)g[REG_RCX], r);
        // CPUID writes the 32-bit registers, which zero-extends them.
        g[REG_RAX] = r[0];
        g[REG_RBX] = r[1];
        g[REG_RCX] = r[2];
        g[REG_RDX] = r[3];
        g[REG_RIP] += 2;
        return;
    }
    pass_on(sig, info, context, &program_segv);
}

static void on_ill(int sig, siginfo_t *info, void *context) {
    ucontext_t *uc = context;
    if (info->si_code > 0 && emulate(uc->uc_mcontext.gregs)) {
        return;
    }
    pass_on(sig, info, context, &program_ill);
}

// The program's handlers are recorded, not installed: CPUID faults and tile instructions must keep reaching
// this shim.
int sigaction(int sig, const struct sigaction *act, struct sigaction *old) {
    struct sigaction *program = program_handler(sig);
    if (!program) {
        return real_sigaction()(sig, act, old);
    }
    if (old) {
        *old = *program;
    }
    if (act) {
        *program = *act;
    }
    return 0;
}

sighandler_t signal(int sig, sighandler_t handler) {
    struct sigaction act = {0}, old;
    act.sa_handler = handler;
    act.sa_flags = SA_RESTART;
    sigemptyset(&act.sa_mask);
    if (sigaction(sig, &act, &old) != 0) {
        return SIG_ERR;
    }
    return old.sa_handler;
}

// `amx` mode: Linux's permission for the tile state is granted (and reported) without asking the kernel, which
// has none to give on this CPU. Every other call goes to libc's `syscall`.
long syscall(long number, ...) {
    va_list ap;
    va_start(ap, number);
    long a[6];
    for (int i = 0; i < 6; i++) {
        a[i] = va_arg(ap, long);
    }
    va_end(ap);
    if (mode == MODE_AMX && installed && number == SYS_arch_prctl) {
        if (a[0] == ARCH_REQ_XCOMP_PERM && a[1] == XFEATURE_XTILEDATA) {
            return 0;
        }
        if (a[0] == ARCH_GET_XCOMP_PERM) {
            long rc = real_syscall()(number, a[0], a[1], a[2], a[3], a[4], a[5]);
            if (rc == 0) {
                *(unsigned long *)a[1] |= (1ul << XFEATURE_XTILECFG) | (1ul << XFEATURE_XTILEDATA);
            }
            return rc;
        }
    }
    return real_syscall()(number, a[0], a[1], a[2], a[3], a[4], a[5]);
}

static void install(int sig, void (*handler)(int, siginfo_t *, void *), struct sigaction *program) {
    struct sigaction sa = {0};
    sa.sa_sigaction = handler;
    // On the program's alternate stack where it sets one (Rust's stack-overflow guard does).
    sa.sa_flags = SA_SIGINFO | SA_ONSTACK | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    program->sa_handler = SIG_DFL;
    if (real_sigaction()(sig, &sa, NULL) != 0) {
        perror("cpu_shim: sigaction");
        exit(97);
    }
}

__attribute__((constructor)) static void start(void) {
    const char *m = getenv("DCPT_SHIM_MODE");
    if (m && strcmp(m, "amx") == 0) {
        mode = MODE_AMX;
    } else if (m && strcmp(m, "avx2") == 0) {
        mode = MODE_AVX2;
    } else if (m && strcmp(m, "avx2-vnni") == 0) {
        mode = MODE_AVX2_VNNI;
    } else if (m && strcmp(m, "avx512") == 0) {
        mode = MODE_AVX512;
    } else if (m && strcmp(m, "avx512-vnni") == 0) {
        mode = MODE_AVX512_VNNI;
    } else {
        fprintf(stderr, "cpu_shim: DCPT_SHIM_MODE must be avx2, avx2-vnni, avx512, avx512-vnni or amx, not %s\n",
                m ? m : "(unset)");
        exit(97);
    }
    install(SIGSEGV, on_segv, &program_segv);
    if (real_syscall()(SYS_arch_prctl, ARCH_SET_CPUID, 0) != 0) {
        perror("cpu_shim: CPUID faulting is not available here (no cpuid_fault in /proc/cpuinfo?)");
        exit(97);
    }
    if (mode == MODE_AVX2_VNNI) {
        unsigned r[4];
        cpuid_real(7, 1, r);
        if (!(r[0] & AVX_VNNI_EAX)) {
            fprintf(stderr, "cpu_shim: avx2-vnni mode needs a CPU with AVX-VNNI\n");
            exit(97);
        }
    } else if (mode != MODE_AVX2) {
        unsigned r[4];
        cpuid_real(7, 0, r);
        if ((r[1] & SKYLAKE_EBX) != SKYLAKE_EBX) {
            fprintf(stderr, "cpu_shim: %s mode needs a CPU with AVX-512 F, DQ, CD, BW and VL\n", m);
            exit(97);
        }
        if (mode == MODE_AVX512_VNNI && !(r[2] & CASCADE_LAKE_ECX)) {
            fprintf(stderr, "cpu_shim: avx512-vnni mode needs a CPU with AVX512_VNNI\n");
            exit(97);
        }
    }
    if (mode == MODE_AMX) {
        install(SIGILL, on_ill, &program_ill);
    }
    installed = 1;
}
