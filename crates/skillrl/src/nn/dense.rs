//! Dense row-major f32 math on the host, shared by skillrl's own CPU kernels ([`super::gru_kernel`],
//! [`super::frozen`]): one matmul entry point over the `gemm` crate, and a direct kernel for the
//! small products of the frozen inference passes.
//!
//! # Why a kernel of our own
//!
//! The host denoiser multiplies tiles of 50–64 latents by weights 8 to 128 wide, about twenty
//! products per tile and step, each a few hundred thousand multiply-adds. At that size the gemm
//! crate's driver (blocking, packing both operands, dispatch) took 12.7% of a profile of one
//! decision, against 30% for its microkernels. The weights are row-major, so their rows are
//! already the contiguous vectors a microkernel reads, and everything fits in L1/L2: the direct
//! kernel reads both operands where they lie. Its arithmetic is the gemm crate's, FMA by FMA (one
//! chain per output over k in order, then one add to the destination), so its results are the
//! same bits (tested), and switching kernels changes no output of the library.
//!
//! The kernel is written once over the few vector operations it needs (`direct`'s `Isa` trait) and
//! compiled for AVX-512 and for AVX2 with FMA, so that CPUs without AVX-512 (the AMD EPYC build
//! machines) skip gemm's driver too: there the driver and its edge kernel were 13% of a profile
//! of one decision.

/// The matmuls below this many multiply-adds run on the calling thread: splitting them costs
/// more than it saves (the threshold flex uses for its own matmuls).
const PARALLEL_MACS: usize = 192 * 192 * 192;

/// A row-major `rows × cols` matrix view, or the transpose of one (`cols × rows` stored).
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    transposed: bool,
}

impl<'a> Mat<'a> {
    /// `data` read as `rows × cols`, row-major.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        debug_assert_eq!(data.len(), rows * cols);
        Self {
            data,
            rows,
            cols,
            transposed: false,
        }
    }

    /// This matrix's transpose, without copying.
    pub fn t(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            transposed: !self.transposed,
            ..self
        }
    }

    /// (row stride, column stride) of the logical matrix in `data`.
    fn strides(&self) -> (isize, isize) {
        if self.transposed {
            (1, self.rows as isize)
        } else {
            (self.cols as isize, 1)
        }
    }
}

/// What a product does with the destination.
#[derive(Clone, Copy)]
enum Epilogue<'a> {
    /// `dst = a·b`.
    Store,
    /// `dst += a·b`.
    Accumulate,
    /// `dst = a·b + bias` on every row, the bias added to the finished product (as burn's
    /// Linear adds it) rather than as its starting value, which for a single row the gemm crate
    /// would round differently.
    Bias(&'a [f32]),
}

/// `dst (rows(a) × cols(b), row-major) = a·b`, or `+= a·b` when `accumulate`.
pub fn matmul(dst: &mut [f32], a: Mat, b: Mat, accumulate: bool) {
    product(dst, a, b, if accumulate { Epilogue::Accumulate } else { Epilogue::Store });
}

/// `dst = a·b + bias`, `bias` added to every row of the product (`cols(b)` values).
pub fn matmul_bias(dst: &mut [f32], a: Mat, b: Mat, bias: &[f32]) {
    assert_eq!(bias.len(), b.cols, "matmul: bias of the wrong size");
    product(dst, a, b, Epilogue::Bias(bias));
}

/// Sums of the columns of a row-major matrix `width` wide, row after row: the bias gradients of
/// the GRU kernel and the Linear op, and the sums of the pooled ops' per-task partials.
pub fn column_sums(m: &[f32], width: usize) -> Vec<f32> {
    let mut sums = vec![0.0f32; width];
    for row in m.chunks_exact(width) {
        for (s, v) in sums.iter_mut().zip(row) {
            *s += v;
        }
    }
    sums
}

/// Every product's one implementation: the direct kernel where it fits, else the gemm crate.
fn product(dst: &mut [f32], a: Mat, b: Mat, epilogue: Epilogue) {
    assert_eq!(a.cols, b.rows, "matmul: inner dimensions differ");
    let (m, n) = (a.rows, b.cols);
    assert_eq!(dst.len(), m * n, "matmul: destination has the wrong size");
    #[cfg(target_arch = "x86_64")]
    if direct::fits(a, b) && direct::matmul(dst, a, b, epilogue) {
        return;
    }
    gemm_crate(dst, a, b, matches!(epilogue, Epilogue::Accumulate));
    if let Epilogue::Bias(bias) = epilogue {
        for row in dst.chunks_mut(n) {
            row.iter_mut().zip(bias).for_each(|(y, b)| *y += b);
        }
    }
}

/// [`matmul`] through the gemm crate.
fn gemm_crate(dst: &mut [f32], a: Mat, b: Mat, accumulate: bool) {
    let (m, n, k) = (a.rows, b.cols, a.cols);
    let (a_rs, a_cs) = a.strides();
    let (b_rs, b_cs) = b.strides();
    let parallelism = if m * n * k >= PARALLEL_MACS {
        gemm::Parallelism::Rayon(0)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the three slices hold exactly the m×k, k×n and m×n elements that the strides
    // address (checked above and in `Mat::new`), and `dst` does not alias `a` or `b` (it is
    // borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a_cs,
            a_rs,
            b.data.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// The direct kernel: `dst` in blocks of [`direct::ROWS`] rows × a few vectors of columns, each
/// block's accumulators in registers for the whole of k; on AVX-512 (four 16-lane vectors, 64
/// columns) or, without it, AVX2 with FMA (two 8-lane vectors, 16 columns).
#[cfg(target_arch = "x86_64")]
mod direct {
    use std::arch::x86_64::*;

    use super::{Epilogue, Mat, PARALLEL_MACS};

    /// Rows per block: 6 × 4 vectors of accumulators on AVX-512 (6 × 2 on AVX2), gemm's own
    /// shapes, leave registers for a row of `b` and the broadcast element of `a`.
    pub(super) const ROWS: usize = 6;

    /// Whether the direct kernel computes `a·b` with the gemm crate's arithmetic: both operands
    /// row-major; one thread's worth of work; k within one gemm depth block (gemm splits k
    /// beyond 512, adding partial sums); and none of the cases gemm sends to its vector–vector
    /// or matrix–vector routines (k ≤ 2, one row, one column), which sum in other orders.
    pub(super) fn fits(a: Mat, b: Mat) -> bool {
        let (m, n, k) = (a.rows, b.cols, a.cols);
        !a.transposed && !b.transposed && m * n * k < PARALLEL_MACS && (3..=512).contains(&k) && m > 1 && n > 1
    }

    /// `dst = a·b` (or `+=`) on the widest vectors this CPU has, for shapes that [`fits`];
    /// `false` (nothing written) on a CPU with neither AVX-512F nor AVX2 and FMA.
    pub(super) fn matmul(dst: &mut [f32], a: Mat, b: Mat, epilogue: Epilogue) -> bool {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F; the caller checked the shapes and the bias.
            unsafe { matmul_avx512(dst, a, b, epilogue) };
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA; the caller checked the shapes and the bias.
            unsafe { matmul_avx2(dst, a, b, epilogue) };
        } else {
            return false;
        }
        true
    }

    /// [`blocks`] on AVX-512.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `dst`, `a` and `b` must hold the elements their shapes
    /// address, as [`super::matmul`] checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn matmul_avx512(dst: &mut [f32], a: Mat, b: Mat, epilogue: Epilogue) {
        // SAFETY: as this function's.
        unsafe { blocks::<Avx512>(dst, a, b, epilogue) }
    }

    /// [`blocks`] on AVX2 with FMA.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA; otherwise as [`matmul_avx512`].
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn matmul_avx2(dst: &mut [f32], a: Mat, b: Mat, epilogue: Epilogue) {
        // SAFETY: as this function's.
        unsafe { blocks::<Avx2>(dst, a, b, epilogue) }
    }

    /// The vector operations the kernel needs, for one instruction set. Every function is
    /// inlined into a caller compiled for that set ([`matmul_avx512`], [`matmul_avx2`]), which
    /// is what makes calling them safe.
    trait Isa {
        /// A vector of `LANES` f32.
        type V: Copy;
        /// Which lanes of a vector lie inside the matrix.
        type Mask: Copy;
        const LANES: usize;
        /// Vectors of columns per block.
        const VECTORS: usize;
        unsafe fn zero() -> Self::V;
        /// The first `lanes` lanes (1..=LANES).
        unsafe fn mask(lanes: usize) -> Self::Mask;
        /// The vector at `p`, only the `mask` lanes read (`None`: all), the others zero.
        unsafe fn load(p: *const f32, mask: Option<Self::Mask>) -> Self::V;
        /// Writes the `mask` lanes of `v` to `p` (`None`: all).
        unsafe fn store(p: *mut f32, mask: Option<Self::Mask>, v: Self::V);
        unsafe fn splat(x: f32) -> Self::V;
        /// a·b + c, rounded once.
        unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
        unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    }

    struct Avx512;

    impl Isa for Avx512 {
        type V = __m512;
        type Mask = __mmask16;
        const LANES: usize = 16;
        const VECTORS: usize = 4;
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            unsafe { _mm512_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn mask(lanes: usize) -> __mmask16 {
            ((1u32 << lanes) - 1) as __mmask16
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, mask: Option<__mmask16>) -> __m512 {
            // SAFETY: the caller's, as for every method here; masked lanes neither load nor fault.
            unsafe {
                match mask {
                    None => _mm512_loadu_ps(p),
                    Some(m) => _mm512_maskz_loadu_ps(m, p),
                }
            }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, mask: Option<__mmask16>, v: __m512) {
            unsafe {
                match mask {
                    None => _mm512_storeu_ps(p, v),
                    Some(m) => _mm512_mask_storeu_ps(p, m, v),
                }
            }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            unsafe { _mm512_set1_ps(x) }
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_add_ps(a, b) }
        }
    }

    struct Avx2;

    impl Isa for Avx2 {
        type V = __m256;
        type Mask = __m256i;
        const LANES: usize = 8;
        const VECTORS: usize = 2;
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            unsafe { _mm256_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn mask(lanes: usize) -> __m256i {
            // Lane i is inside when i < lanes: its sign bit set, as maskload reads it.
            unsafe { _mm256_cmpgt_epi32(_mm256_set1_epi32(lanes as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, mask: Option<__m256i>) -> __m256 {
            unsafe {
                match mask {
                    None => _mm256_loadu_ps(p),
                    Some(m) => _mm256_maskload_ps(p, m),
                }
            }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, mask: Option<__m256i>, v: __m256) {
            unsafe {
                match mask {
                    None => _mm256_storeu_ps(p, v),
                    Some(m) => _mm256_maskstore_ps(p, m, v),
                }
            }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            unsafe { _mm256_set1_ps(x) }
        }
        #[inline(always)]
        unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_add_ps(a, b) }
        }
    }

    /// `dst = a·b` (or `+=`) block by block.
    ///
    /// # Safety
    /// The CPU must have `I`'s instructions; the matrices as [`matmul_avx512`]'s.
    #[inline(always)]
    unsafe fn blocks<I: Isa>(dst: &mut [f32], a: Mat, b: Mat, epilogue: Epilogue) {
        let (m, n, k) = (a.rows, b.cols, a.cols);
        let cols = I::LANES * I::VECTORS;
        for col in (0..n).step_by(cols) {
            let width = (n - col).min(cols);
            let vectors = width.div_ceil(I::LANES);
            let last = width - I::LANES * (vectors - 1);
            // SAFETY: the CPU has `I`'s instructions (the caller's guarantee).
            let mask = (last < I::LANES).then(|| unsafe { I::mask(last) });
            for row in (0..m).step_by(ROWS) {
                let rows = (m - row).min(ROWS);
                let at = Panel {
                    dst: dst[row * n + col..].as_mut_ptr(),
                    a: a.data[row * k..].as_ptr(),
                    b: b.data[col..].as_ptr(),
                    k,
                    a_rs: k,
                    b_rs: n,
                    dst_rs: n,
                    mask,
                    epilogue: match epilogue {
                        Epilogue::Bias(bias) => Tail::Bias(bias[col..].as_ptr()),
                        Epilogue::Accumulate => Tail::Accumulate,
                        Epilogue::Store => Tail::Store,
                    },
                };
                // SAFETY: the block's rows and columns lie inside the three matrices. (An AVX2
                // block has at most two vectors: its three- and four-vector arms never run.)
                unsafe {
                    match vectors {
                        4 => rows_of::<I, 4>(rows, at),
                        3 => rows_of::<I, 3>(rows, at),
                        2 => rows_of::<I, 2>(rows, at),
                        _ => rows_of::<I, 1>(rows, at),
                    }
                }
            }
        }
    }

    /// [`block`] for `rows` rows of `V` vectors.
    #[inline(always)]
    unsafe fn rows_of<I: Isa, const V: usize>(rows: usize, at: Panel<I::Mask>) {
        // SAFETY: as for `block`, which the caller guarantees.
        unsafe {
            match rows {
                6 => block::<I, 6, V>(at),
                5 => block::<I, 5, V>(at),
                4 => block::<I, 4, V>(at),
                3 => block::<I, 3, V>(at),
                2 => block::<I, 2, V>(at),
                _ => block::<I, 1, V>(at),
            }
        }
    }

    /// One block's place in the three matrices (pointers to its first elements, row strides).
    #[derive(Clone, Copy)]
    struct Panel<M> {
        dst: *mut f32,
        a: *const f32,
        b: *const f32,
        k: usize,
        a_rs: usize,
        b_rs: usize,
        dst_rs: usize,
        /// Lanes of the block's last vector inside the matrix (`None`: all of them).
        mask: Option<M>,
        epilogue: Tail,
    }

    /// The block's [`Epilogue`], its bias from the block's first column.
    #[derive(Clone, Copy)]
    enum Tail {
        Store,
        Accumulate,
        Bias(*const f32),
    }

    /// `R` rows × `V` vectors of `dst` from `R` rows of `a` and `V` vectors of columns of `b`.
    ///
    /// # Safety
    /// The CPU must have `I`'s instructions, and `p` must address a block inside its three
    /// matrices.
    #[inline(always)]
    unsafe fn block<I: Isa, const R: usize, const V: usize>(p: Panel<I::Mask>) {
        // The lanes of vector `v` that lie inside the matrix.
        let lanes = |v: usize| if v + 1 == V { p.mask } else { None };
        // SAFETY (this function): every address is inside its matrix ([`blocks`]); lanes outside
        // it are masked, and masked lanes neither load nor fault.
        let mut acc = [[unsafe { I::zero() }; V]; R];
        for i in 0..p.k {
            let b_row = unsafe { p.b.add(i * p.b_rs) };
            let b: [I::V; V] = std::array::from_fn(|v| unsafe { I::load(b_row.add(I::LANES * v), lanes(v)) });
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = unsafe { I::splat(*p.a.add(r * p.a_rs + i)) };
                for (acc, b) in acc.iter_mut().zip(&b) {
                    *acc = unsafe { I::fmadd(x, *b, *acc) };
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, acc) in acc.iter().enumerate() {
                let dst = unsafe { p.dst.add(r * p.dst_rs + I::LANES * v) };
                let out = match p.epilogue {
                    Tail::Store => *acc,
                    Tail::Accumulate => unsafe { I::add(I::load(dst, lanes(v)), *acc) },
                    Tail::Bias(bias) => unsafe { I::add(*acc, I::load(bias.add(I::LANES * v), lanes(v))) },
                };
                unsafe { I::store(dst, lanes(v), out) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn same_bits(x: &[f32], y: &[f32]) -> bool {
        x.iter().zip(y).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// Deterministic values in (−1, 1) that differ in every element.
    fn values(len: usize, salt: f32) -> Vec<f32> {
        (0..len).map(|i| ((i as f32 + salt) * 0.618_034).sin()).collect()
    }

    /// Every shape the direct kernel takes at the edges of its blocks (rows around multiples of
    /// 6, columns around multiples of 16 and 64, the denoiser's widths), and some it refuses.
    fn shapes() -> impl Iterator<Item = (usize, usize, usize)> {
        let rows = [1, 2, 5, 6, 7, 12, 13, 50, 64];
        let cols = [1, 2, 8, 15, 16, 17, 32, 63, 64, 65, 128, 130];
        let depths = [1, 2, 3, 8, 16, 128, 300, 512, 513];
        rows.into_iter()
            .flat_map(move |m| cols.into_iter().flat_map(move |n| depths.into_iter().map(move |k| (m, n, k))))
    }

    /// One instruction set's direct kernel.
    #[cfg(target_arch = "x86_64")]
    type Kernel = fn(&mut [f32], Mat, Mat, Epilogue);

    /// The direct kernels this CPU can run, by name: on an AVX-512 machine the AVX2 one too, so
    /// that both are checked where either runs.
    #[cfg(target_arch = "x86_64")]
    fn kernels() -> Vec<(&'static str, Kernel)> {
        let mut kernels: Vec<(&'static str, Kernel)> = Vec::new();
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F; the test passes matching shapes.
            kernels.push(("avx512", |d, a, b, e| unsafe { direct::matmul_avx512(d, a, b, e) }));
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA; the test passes matching shapes.
            kernels.push(("avx2", |d, a, b, e| unsafe { direct::matmul_avx2(d, a, b, e) }));
        }
        kernels
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn direct_kernels_are_the_gemm_crates_arithmetic_bit_for_bit() {
        let kernels = kernels();
        assert!(!kernels.is_empty(), "no direct kernel runs on this CPU");
        for (m, n, k) in shapes() {
            let (a, b) = (values(m * k, 0.5), values(k * n, 7.25));
            let (a, b) = (Mat::new(&a, m, k), Mat::new(&b, k, n));
            if !direct::fits(a, b) {
                continue;
            }
            for &(name, kernel) in &kernels {
                for accumulate in [false, true] {
                    let mut ours = values(m * n, 3.0);
                    let mut theirs = ours.clone();
                    kernel(&mut ours, a, b, if accumulate { Epilogue::Accumulate } else { Epilogue::Store });
                    gemm_crate(&mut theirs, a, b, accumulate);
                    assert!(
                        same_bits(&ours, &theirs),
                        "{name}: {m}×{k}·{k}×{n}, accumulate {accumulate}: results differ from the gemm crate's"
                    );
                }
                // With a bias: the gemm crate's product, then the bias added row by row.
                let bias = values(n, 11.0);
                let mut ours = vec![f32::NAN; m * n];
                kernel(&mut ours, a, b, Epilogue::Bias(&bias));
                let mut theirs = vec![0.0; m * n];
                gemm_crate(&mut theirs, a, b, false);
                let biased: Vec<f32> = theirs.iter().enumerate().map(|(i, y)| y + bias[i % n]).collect();
                assert!(
                    same_bits(&ours, &biased),
                    "{name}: {m}×{k}·{k}×{n} + bias: results differ from the gemm crate's"
                );
            }
        }
    }

    #[test]
    fn matmul_matches_a_sum_in_f64() {
        for (m, n, k) in shapes() {
            let (a, b, c) = (values(m * k, 0.5), values(k * n, 7.25), values(m * n, 3.0));
            // `bt` is b stored transposed, to cover the transposed views too.
            let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            for (b_view, accumulate) in [(Mat::new(&b, k, n), true), (Mat::new(&bt, n, k).t(), false)] {
                let mut out = c.clone();
                matmul(&mut out, Mat::new(&a, m, k), b_view, accumulate);
                for (i, &got) in out.iter().enumerate() {
                    let (r, j) = (i / n, i % n);
                    let dot: f64 = (0..k).map(|p| a[r * k + p] as f64 * b[p * n + j] as f64).sum();
                    let want = dot + if accumulate { c[i] as f64 } else { 0.0 };
                    // f32 rounding of k products and sums, each below 1 in size.
                    assert!(
                        (got as f64 - want).abs() <= 2e-7 * (k as f64 + 1.0),
                        "{m}×{k}·{k}×{n}, element {i}: {got} against {want}"
                    );
                }
            }
        }
    }
}
