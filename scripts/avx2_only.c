// An LD_PRELOAD shim that makes this process (and what it starts) see an AVX2 CPU: the CPUID bits of the
// AVX-512 family, VNNI (both encodings), AVX512_BF16, AVX-512 FP16 and AMX read as absent. Everything that
// picks its kernels from CPUID then takes its AVX2 ones: dcpt and the `gemm` crate inside it, ONNX Runtime's
// MLAS, OpenVINO and oneDNN, PyTorch. So one AVX-512 machine can time every engine side by side as an
// AVX2-only CPU (an AMD Zen 3, an Intel before Ice Lake) runs them, which `DCPT_CPU=avx2` alone cannot do:
// it caps only dcpt's own routines. Use it through `scripts/as-avx2-cpu`.
//
// How: Linux's CPUID faulting (`arch_prctl(ARCH_SET_CPUID, 0)`, the `cpuid_fault` flag in /proc/cpuinfo) makes
// every CPUID instruction of the thread raise SIGSEGV; the handler runs the real CPUID with faulting lifted,
// clears the bits, writes the registers and steps over the instruction. The setting is inherited by threads
// and forks and reset by exec, where LD_PRELOAD sets it again. A program's own SIGSEGV handler (rustc installs
// one, for its backtraces) is taken over here: `sigaction` and `signal` for SIGSEGV record it, and every fault
// that is not a CPUID goes on to it. What this does not change: the core (timings are of this machine's core
// running AVX2 code, not of another CPU), the cache sizes in sysfs (`as-avx2-cpu --zen3-caches` changes those),
// XGETBV's state bits, and what glibc chose before this ran (its memcpy stays the AVX-512 one).

#define _GNU_SOURCE
#include <asm/prctl.h>
#include <cpuid.h>
#include <dlfcn.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

#ifndef ARCH_SET_CPUID
#define ARCH_SET_CPUID 0x1012
#endif

#define BIT(n) (1u << (n))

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

static void cpuid_masked(unsigned leaf, unsigned sub, unsigned r[4]) {
    // Faulting off for the real instruction, then on again.
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 1);
    __cpuid_count(leaf, sub, r[0], r[1], r[2], r[3]);
    syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0);
    if (leaf == 7 && sub == 0) {
        r[1] &= ~LEAF7_EBX;
        r[2] &= ~LEAF7_ECX;
        r[3] &= ~LEAF7_EDX;
    } else if (leaf == 7 && sub == 1) {
        r[0] &= ~LEAF7_1_EAX;
        r[3] &= ~LEAF7_1_EDX;
    } else if (leaf == 0x24) {
        // The AVX10 leaf: nothing to report without its bit.
        r[0] = r[1] = r[2] = r[3] = 0;
    }
}

typedef int (*sigaction_fn)(int, const struct sigaction *, struct sigaction *);

static sigaction_fn real_sigaction(void) {
    static sigaction_fn real;
    if (!real) {
        real = (sigaction_fn)dlsym(RTLD_NEXT, "sigaction");
    }
    return real;
}

// The program's SIGSEGV disposition (SIG_DFL until it sets one), and whether this shim's handler is in place.
static struct sigaction program_segv;
static int installed;

static void on_segv(int sig, siginfo_t *info, void *context) {
    ucontext_t *uc = context;
    greg_t *g = uc->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)g[REG_RIP];
    if (ip[0] == 0x0f && ip[1] == 0xa2) {
        unsigned r[4];
        cpuid_masked((unsigned)g[REG_RAX], (unsigned)g[REG_RCX], r);
        // CPUID writes the 32-bit registers, which zero-extends them.
        g[REG_RAX] = r[0];
        g[REG_RBX] = r[1];
        g[REG_RCX] = r[2];
        g[REG_RDX] = r[3];
        g[REG_RIP] += 2;
        return;
    }
    // A real fault: the program's handler, or the default action when the instruction faults again.
    if (program_segv.sa_flags & SA_SIGINFO) {
        program_segv.sa_sigaction(sig, info, context);
    } else if (program_segv.sa_handler != SIG_DFL && program_segv.sa_handler != SIG_IGN) {
        program_segv.sa_handler(sig);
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

// The program's SIGSEGV handler is recorded, not installed: CPUID faults must keep reaching `on_segv`.
int sigaction(int sig, const struct sigaction *act, struct sigaction *old) {
    if (sig != SIGSEGV || !installed) {
        return real_sigaction()(sig, act, old);
    }
    if (old) {
        *old = program_segv;
    }
    if (act) {
        program_segv = *act;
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

__attribute__((constructor)) static void hide_avx512(void) {
    struct sigaction sa = {0};
    sa.sa_sigaction = on_segv;
    // On the program's alternate stack where it sets one (Rust's stack-overflow guard does).
    sa.sa_flags = SA_SIGINFO | SA_ONSTACK | SA_NODEFER;
    sigemptyset(&sa.sa_mask);
    program_segv.sa_handler = SIG_DFL;
    if (real_sigaction()(SIGSEGV, &sa, NULL) != 0 || syscall(SYS_arch_prctl, ARCH_SET_CPUID, 0) != 0) {
        perror("avx2_only: CPUID faulting is not available here (no cpuid_fault in /proc/cpuinfo?)");
        exit(97);
    }
    installed = 1;
}
