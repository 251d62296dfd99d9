//! This CPU's limit for the stages' arithmetic: f32 fused multiply-adds with every operand in a
//! register, run on each of rayon's threads at once. No stage can do its FLOPs faster, so the
//! side-by-side table (`scripts/bench/peer.sh`) sets each stage's GFLOP/s beside this one.

use std::hint::black_box;

/// f32 multiply-adds per thread in one call: about 0.12 s of the build machine's cores.
const PER_THREAD: u64 = 10_240_000_000;

/// FLOPs of one call on `threads` threads (2 per multiply-add).
pub fn flops(threads: usize) -> u64 {
    2 * PER_THREAD * threads as u64
}

/// Defines `unsafe fn $name(rounds)`: `rounds` rounds of one multiply-add on each of the listed
/// registers, in assembly. Written with intrinsics or as arrays of
/// floats, the compiler moved the accumulators between registers and the stack on every round,
/// and the loop measured 5–120 GFLOP/s a core instead of the CPU's rate. The registers are
/// independent chains: more of them than FMA's latency (4 cycles) times its issue ports (2), so
/// the loop waits on throughput and not on a chain.
macro_rules! fma_loop {
    ($name:ident, $features:literal, $set1:ident, $class:ident, [$($reg:tt),+]) => {
        /// `rounds` rounds of multiply-adds in registers (see `fma_loop!`).
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(rounds: u64) {
            use std::arch::x86_64::$set1;
            // Opaque operands, so that nothing is folded; zero converges to 1 under them.
            let (b, c) = ($set1(black_box(0.999_99)), $set1(black_box(1e-5)));
            // SAFETY: the block writes only the registers it declares, and the caller has checked
            // that the CPU has the function's target features.
            unsafe {
                std::arch::asm!(
                    $(concat!("vxorps ", $reg, ", ", $reg, ", ", $reg),)+
                    "2:",
                    $(concat!("vfmadd213ps ", $reg, ", {b}, {c}"),)+
                    "dec {n}",
                    "jnz 2b",
                    n = inout(reg) rounds => _,
                    b = in($class) b,
                    c = in($class) c,
                    $(out($reg) _,)+
                    options(nostack, nomem),
                );
            }
        }
    };
}

/// Multiply-adds per round of [`fma_avx512`]: 16 registers of 16 lanes.
const ROUND_AVX512: u64 = 16 * 16;
fma_loop!(
    fma_avx512,
    "avx512f",
    _mm512_set1_ps,
    zmm_reg,
    [
        "zmm0", "zmm1", "zmm2", "zmm3", "zmm4", "zmm5", "zmm6", "zmm7", "zmm8", "zmm9", "zmm10", "zmm11", "zmm12", "zmm13", "zmm14",
        "zmm15"
    ]
);

/// Multiply-adds per round of [`fma_avx2`]: 10 of its 16 registers, of 8 lanes.
const ROUND_AVX2: u64 = 10 * 8;
fma_loop!(
    fma_avx2,
    "avx2,fma",
    _mm256_set1_ps,
    ymm_reg,
    ["ymm0", "ymm1", "ymm2", "ymm3", "ymm4", "ymm5", "ymm6", "ymm7", "ymm8", "ymm9"]
);

/// One thread's share of a call, [`PER_THREAD`] multiply-adds, at the widest vector the CPU has.
fn one_thread() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, all that the function's target features ask for.
            unsafe { fma_avx512(PER_THREAD / ROUND_AVX512) };
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: as above, for AVX2 and FMA.
            unsafe { fma_avx2(PER_THREAD / ROUND_AVX2) };
            return;
        }
    }
    // Elsewhere the compiler's own loop, which measures below the limit (see `fma_loop!`).
    let mut acc = [1.0f32; 64];
    let (b, c) = (black_box(0.999_99f32), black_box(1e-5f32));
    for _ in 0..PER_THREAD / 64 {
        for x in acc.iter_mut() {
            *x = x.mul_add(b, c);
        }
    }
    black_box(acc);
}

/// One call: every thread of rayon's pool runs its share at once.
pub fn run() {
    rayon::broadcast(|_| one_thread());
}
