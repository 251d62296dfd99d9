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
    {
        if direct::fits(a, b) && std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, the kernel's only target feature; the shapes and the
            // bias were checked above.
            return unsafe { direct::matmul(dst, a, b, epilogue) };
        }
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

/// The direct AVX-512 kernel: `dst` in blocks of [`direct::ROWS`] rows × up to 64 columns, each
/// block's accumulators in registers for the whole of k.
#[cfg(target_arch = "x86_64")]
mod direct {
    use std::arch::x86_64::*;

    use super::{Epilogue, Mat, PARALLEL_MACS};

    /// Rows per block: 6 × 4 vectors of accumulators, gemm's own AVX-512 shape, leave registers
    /// for a row of `b` and the broadcast element of `a`.
    pub(super) const ROWS: usize = 6;
    /// Columns per block: four 16-lane vectors.
    const COLS: usize = 64;

    /// Whether the direct kernel computes `a·b` with the gemm crate's arithmetic: both operands
    /// row-major; one thread's worth of work; k within one gemm depth block (gemm splits k
    /// beyond 512, adding partial sums); and none of the cases gemm sends to its vector–vector
    /// or matrix–vector routines (k ≤ 2, one row, one column), which sum in other orders.
    pub(super) fn fits(a: Mat, b: Mat) -> bool {
        let (m, n, k) = (a.rows, b.cols, a.cols);
        !a.transposed && !b.transposed && m * n * k < PARALLEL_MACS && (3..=512).contains(&k) && m > 1 && n > 1
    }

    /// `dst = a·b` (or `+=`), for shapes that [`fits`].
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `dst`, `a` and `b` must hold the elements their shapes
    /// address, as [`super::matmul`] checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn matmul(dst: &mut [f32], a: Mat, b: Mat, epilogue: Epilogue) {
        let (m, n, k) = (a.rows, b.cols, a.cols);
        for col in (0..n).step_by(COLS) {
            let width = (n - col).min(COLS);
            let vectors = width.div_ceil(16);
            // The last vector's lanes inside the matrix.
            let mask: __mmask16 = (1u32 << (width - 16 * (vectors - 1))).wrapping_sub(1) as __mmask16;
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
                // SAFETY: the block's rows and columns lie inside the three matrices.
                unsafe {
                    match vectors {
                        4 => rows_of::<4>(rows, at),
                        3 => rows_of::<3>(rows, at),
                        2 => rows_of::<2>(rows, at),
                        _ => rows_of::<1>(rows, at),
                    }
                }
            }
        }
    }

    /// [`block`] for `rows` rows of `V` vectors.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn rows_of<const V: usize>(rows: usize, at: Panel) {
        // SAFETY: as for `block`, which the caller guarantees.
        unsafe {
            match rows {
                6 => block::<6, V>(at),
                5 => block::<5, V>(at),
                4 => block::<4, V>(at),
                3 => block::<3, V>(at),
                2 => block::<2, V>(at),
                _ => block::<1, V>(at),
            }
        }
    }

    /// One block's place in the three matrices (pointers to its first elements, row strides).
    #[derive(Clone, Copy)]
    struct Panel {
        dst: *mut f32,
        a: *const f32,
        b: *const f32,
        k: usize,
        a_rs: usize,
        b_rs: usize,
        dst_rs: usize,
        /// Lanes of the block's last vector inside the matrix.
        mask: __mmask16,
        epilogue: Tail,
    }

    /// The block's [`Epilogue`], its bias from the block's first column.
    #[derive(Clone, Copy)]
    enum Tail {
        Store,
        Accumulate,
        Bias(*const f32),
    }

    /// The lanes of vector `v` of `V` that lie inside the matrix.
    #[inline(always)]
    fn lanes<const V: usize>(v: usize, mask: __mmask16) -> __mmask16 {
        if v + 1 == V { mask } else { !0 }
    }

    /// `R` rows × `V` vectors of `dst` from `R` rows of `a` and `V` vectors of columns of `b`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, and `p` must address a block inside its three matrices.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block<const R: usize, const V: usize>(p: Panel) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for i in 0..p.k {
            // SAFETY (this block): every address is inside its matrix ([`matmul`]); lanes
            // outside it are masked, and masked lanes neither load nor fault.
            let b_row = unsafe { p.b.add(i * p.b_rs) };
            let b: [__m512; V] = std::array::from_fn(|v| unsafe { _mm512_maskz_loadu_ps(lanes::<V>(v, p.mask), b_row.add(16 * v)) });
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(unsafe { *p.a.add(r * p.a_rs + i) });
                for (acc, b) in acc.iter_mut().zip(&b) {
                    *acc = _mm512_fmadd_ps(x, *b, *acc);
                }
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            for (v, acc) in acc.iter().enumerate() {
                let lanes = lanes::<V>(v, p.mask);
                let dst = unsafe { p.dst.add(r * p.dst_rs + 16 * v) };
                let out = match p.epilogue {
                    Tail::Store => *acc,
                    Tail::Accumulate => _mm512_add_ps(unsafe { _mm512_maskz_loadu_ps(lanes, dst) }, *acc),
                    Tail::Bias(bias) => _mm512_add_ps(*acc, unsafe { _mm512_maskz_loadu_ps(lanes, bias.add(16 * v)) }),
                };
                unsafe { _mm512_mask_storeu_ps(dst, lanes, out) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in (−1, 1) that differ in every element.
    fn values(len: usize, salt: f32) -> Vec<f32> {
        (0..len).map(|i| ((i as f32 + salt) * 0.618_034).sin()).collect()
    }

    /// Every shape the direct kernel takes at the edges of its blocks (rows around multiples of
    /// 6, columns around multiples of 16 and 64, the denoiser's widths), and some it refuses.
    fn shapes() -> impl Iterator<Item = (usize, usize, usize)> {
        let rows = [1, 2, 5, 6, 7, 12, 13, 50, 64];
        let cols = [1, 2, 8, 15, 16, 17, 32, 63, 64, 65, 128, 130];
        let depths = [1, 2, 3, 8, 16, 128, 300, 513];
        rows.into_iter()
            .flat_map(move |m| cols.into_iter().flat_map(move |n| depths.into_iter().map(move |k| (m, n, k))))
    }

    #[test]
    fn matmul_is_the_gemm_crates_arithmetic_bit_for_bit() {
        for (m, n, k) in shapes() {
            let (a, b) = (values(m * k, 0.5), values(k * n, 7.25));
            for accumulate in [false, true] {
                let mut ours = values(m * n, 3.0);
                let mut theirs = ours.clone();
                matmul(&mut ours, Mat::new(&a, m, k), Mat::new(&b, k, n), accumulate);
                gemm_crate(&mut theirs, Mat::new(&a, m, k), Mat::new(&b, k, n), accumulate);
                let same = ours.iter().zip(&theirs).all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(
                    same,
                    "{m}×{k}·{k}×{n}, accumulate {accumulate}: results differ from the gemm crate's"
                );
            }
            // With a bias: the gemm crate's product, then the bias added row by row.
            let bias = values(n, 11.0);
            let mut ours = vec![f32::NAN; m * n];
            matmul_bias(&mut ours, Mat::new(&a, m, k), Mat::new(&b, k, n), &bias);
            let mut theirs = vec![0.0; m * n];
            gemm_crate(&mut theirs, Mat::new(&a, m, k), Mat::new(&b, k, n), false);
            let biased = theirs.iter().enumerate().map(|(i, y)| y + bias[i % n]);
            assert!(
                ours.iter().zip(biased).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{m}×{k}·{k}×{n} + bias: results differ from the gemm crate's"
            );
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
