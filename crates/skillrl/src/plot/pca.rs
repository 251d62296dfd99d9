//! Principal component analysis, for looking at latent spaces in two dimensions.
//!
//! The thesis' Figure 4.3 fits the axes on the posterior latents of the dataset and projects
//! samples of the diffusion prior and of the VAE prior onto *those* axes, so that the three clouds
//! share one coordinate system: [`Pca::fit`] and [`Pca::project`] are separate for that reason.
//!
//! Latents have at most a few dozen dimensions, so the covariance matrix is formed explicitly and
//! diagonalised with the cyclic Jacobi method: simple, accurate to machine precision for symmetric
//! matrices, and fast enough for `dim` ≤ 64. Everything is computed in `f64`, because the
//! covariance of many `f32` points accumulates rounding error that `f32` would keep.

/// Principal axes fitted on a point set.
///
/// Sign convention: principal axes are only defined up to sign, so each axis is flipped to make
/// its entry of largest absolute value positive (the first such entry where several tie). The
/// result is deterministic, and the same data give the same picture on every run.
#[derive(Debug, Clone, PartialEq)]
pub struct Pca {
    dim: usize,
    mean: Vec<f64>,
    /// `components × dim`, row-major: row `k` is the `k`-th axis, of unit length.
    axes: Vec<f64>,
    /// Sample variance of the fitting data along each axis (the covariance's eigenvalues).
    variances: Vec<f64>,
    /// Trace of the covariance: the variance summed over all `dim` directions.
    total_variance: f64,
}

impl Pca {
    /// Fits the mean and the top `components` principal axes of `n` points of dimension `dim`
    /// stored row-major in `data`. The covariance is the sample covariance (divided by `n - 1`).
    ///
    /// Axes are ordered by decreasing variance; axes of equal variance are any orthonormal basis
    /// of their eigenspace (still deterministic).
    ///
    /// # Panics
    /// If `data.len() != n * dim`, `n < 2`, `dim == 0`, `components == 0` or `components > dim`.
    pub fn fit(data: &[f32], n: usize, dim: usize, components: usize) -> Pca {
        assert!(dim > 0, "Pca::fit: dim must be positive");
        assert_eq!(
            data.len(),
            n * dim,
            "Pca::fit: data holds {} values, not n × dim = {n} × {dim}",
            data.len()
        );
        assert!(n >= 2, "Pca::fit: a covariance needs at least 2 points, got {n}");
        assert!(
            (1..=dim).contains(&components),
            "Pca::fit: components must be in 1..={dim}, got {components}"
        );

        let mut mean = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for (m, &v) in mean.iter_mut().zip(row) {
                *m += f64::from(v);
            }
        }
        for m in &mut mean {
            *m /= n as f64;
        }

        // Upper triangle only, mirrored afterwards: half the work of the full outer products.
        let mut cov = vec![0.0f64; dim * dim];
        let mut centred = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for ((c, &v), m) in centred.iter_mut().zip(row).zip(&mean) {
                *c = f64::from(v) - m;
            }
            for i in 0..dim {
                let ci = centred[i];
                for j in i..dim {
                    cov[i * dim + j] += ci * centred[j];
                }
            }
        }
        let denom = (n - 1) as f64;
        for i in 0..dim {
            for j in i..dim {
                let v = cov[i * dim + j] / denom;
                cov[i * dim + j] = v;
                cov[j * dim + i] = v;
            }
        }
        let total_variance = (0..dim).map(|i| cov[i * dim + i]).sum();

        let (values, vectors) = jacobi_eigen(cov, dim);
        let mut order: Vec<usize> = (0..dim).collect();
        // Stable sort: equal eigenvalues keep the solver's order, so ties stay deterministic.
        order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));

        let mut axes = Vec::with_capacity(components * dim);
        let mut variances = Vec::with_capacity(components);
        for &k in &order[..components] {
            let mut axis: Vec<f64> = (0..dim).map(|i| vectors[i * dim + k]).collect();
            let mut largest = 0;
            for (i, v) in axis.iter().enumerate() {
                if v.abs() > axis[largest].abs() {
                    largest = i;
                }
            }
            if axis[largest] < 0.0 {
                axis.iter_mut().for_each(|v| *v = -*v);
            }
            axes.extend_from_slice(&axis);
            // Rounding can leave the eigenvalue of a flat direction at -1e-17; a variance is ≥ 0.
            variances.push(values[k].max(0.0));
        }
        Pca {
            dim,
            mean,
            axes,
            variances,
            total_variance,
        }
    }

    /// Coordinates of `n` points (row-major, `dim` values each) on the fitted axes: `n ×
    /// components` values, row-major. The points need not be the fitting data.
    ///
    /// # Panics
    /// If `data.len() != n * dim`.
    pub fn project(&self, data: &[f32], n: usize) -> Vec<f32> {
        let dim = self.dim;
        assert_eq!(
            data.len(),
            n * dim,
            "Pca::project: data holds {} values, not n × dim = {n} × {dim}",
            data.len()
        );
        let mut out = Vec::with_capacity(n * self.components());
        let mut centred = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for ((c, &v), m) in centred.iter_mut().zip(row).zip(&self.mean) {
                *c = f64::from(v) - m;
            }
            for axis in self.axes.chunks_exact(dim) {
                let dot: f64 = axis.iter().zip(&centred).map(|(a, c)| a * c).sum();
                out.push(dot as f32);
            }
        }
        out
    }

    /// The share of the total variance (over all `dim` directions) that each kept axis carries.
    /// All zeros when the fitting points were identical.
    pub fn explained_variance_ratio(&self) -> Vec<f64> {
        if self.total_variance <= 0.0 {
            return vec![0.0; self.variances.len()];
        }
        self.variances.iter().map(|v| v / self.total_variance).collect()
    }

    /// Sample variance of the fitting data along each kept axis, largest first.
    pub fn explained_variance(&self) -> &[f64] {
        &self.variances
    }

    /// The mean of the fitting data (`dim` values).
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Principal axis `k` (0 = largest variance): a unit vector of `dim` values.
    ///
    /// # Panics
    /// If `k >= self.components()`.
    pub fn axis(&self, k: usize) -> &[f64] {
        &self.axes[k * self.dim..(k + 1) * self.dim]
    }

    /// Dimension of the points.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of kept axes.
    pub fn components(&self) -> usize {
        self.variances.len()
    }
}

/// Eigen-decomposition of the symmetric `dim × dim` matrix `a` (row-major) by cyclic Jacobi
/// rotations: returns the eigenvalues and the eigenvectors as the columns of a row-major matrix.
fn jacobi_eigen(mut a: Vec<f64>, dim: usize) -> (Vec<f64>, Vec<f64>) {
    let mut v = vec![0.0f64; dim * dim];
    for i in 0..dim {
        v[i * dim + i] = 1.0;
    }
    let norm2: f64 = a.iter().map(|x| x * x).sum();
    // Jacobi converges quadratically once the off-diagonal part is small; 10 sweeps is typical
    // for dim ≤ 64, so 100 is a guard against an endless loop, not a limit that is ever reached.
    for _sweep in 0..100 {
        let off2: f64 = (0..dim)
            .flat_map(|i| (0..dim).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * dim + j] * a[i * dim + j])
            .sum();
        if off2 <= norm2 * 1e-30 {
            break;
        }
        for p in 0..dim {
            for q in p + 1..dim {
                let apq = a[p * dim + q];
                if apq == 0.0 {
                    continue;
                }
                // The rotation J (c at pp and qq, s at pq, -s at qp) with (Jᵀ A J)_pq = 0; t = s/c
                // is the smaller root of t² + 2θt - 1 = 0, which keeps the rotation below 45°
                // and the iteration stable.
                let theta = (a[q * dim + q] - a[p * dim + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..dim {
                    let (akp, akq) = (a[k * dim + p], a[k * dim + q]);
                    a[k * dim + p] = c * akp - s * akq;
                    a[k * dim + q] = s * akp + c * akq;
                }
                for k in 0..dim {
                    let (apk, aqk) = (a[p * dim + k], a[q * dim + k]);
                    a[p * dim + k] = c * apk - s * aqk;
                    a[q * dim + k] = s * apk + c * aqk;
                }
                for k in 0..dim {
                    let (vkp, vkq) = (v[k * dim + p], v[k * dim + q]);
                    v[k * dim + p] = c * vkp - s * vkq;
                    v[k * dim + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let values = (0..dim).map(|i| a[i * dim + i]).collect();
    (values, v)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A V = V Λ and Vᵀ V = I for a dense symmetric matrix with distinct eigenvalues.
    #[test]
    fn jacobi_diagonalises_a_symmetric_matrix() {
        let dim = 6;
        let mut a = vec![0.0f64; dim * dim];
        for i in 0..dim {
            for j in 0..dim {
                // A fixed, dense, symmetric matrix (no randomness needed).
                a[i * dim + j] = 1.0 / (1.0 + (i + j) as f64) + if i == j { i as f64 } else { 0.0 };
            }
        }
        let (values, v) = jacobi_eigen(a.clone(), dim);
        for k in 0..dim {
            for i in 0..dim {
                let av: f64 = (0..dim).map(|j| a[i * dim + j] * v[j * dim + k]).sum();
                assert!((av - values[k] * v[i * dim + k]).abs() < 1e-12, "A v_{k} != λ v_{k} at row {i}");
            }
            for l in 0..dim {
                let dot: f64 = (0..dim).map(|i| v[i * dim + k] * v[i * dim + l]).sum();
                let want = if k == l { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "v_{k} · v_{l} = {dot}");
            }
        }
    }

    #[test]
    fn identical_points_give_zero_ratios_not_nan() {
        let pca = Pca::fit(&[1.0, 2.0, 1.0, 2.0, 1.0, 2.0], 3, 2, 2);
        assert_eq!(pca.explained_variance_ratio(), vec![0.0, 0.0]);
        assert_eq!(pca.project(&[1.0, 2.0], 1), vec![0.0, 0.0]);
    }
}
