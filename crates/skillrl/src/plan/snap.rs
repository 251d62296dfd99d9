//! Discrete skills for planning (thesis §3.4.2; reference-spec.md §7.3): snapping a continuous
//! plan onto a VQ codebook (the "modified CEM", whose candidates are quantised before the world
//! model sees them), and enumerating every code sequence (VQSkills' public code plans by
//! exhaustive search).

use crate::error::{Error, Result};

/// k code vectors of `dim` numbers each.
#[derive(Debug, Clone, PartialEq)]
pub struct Codebook {
    vectors: Vec<f32>,
    dim: usize,
}

impl Codebook {
    /// The codebook whose rows are `vectors` (`[k, dim]`, row-major).
    pub fn new(vectors: Vec<f32>, dim: usize) -> Result<Self> {
        if dim == 0 || vectors.is_empty() || !vectors.len().is_multiple_of(dim) {
            return Err(Error::config(
                format!("a codebook of {} values does not split into vectors of size {dim}", vectors.len()),
                "pass k·dim values, k ≥ 1 codes of the latent size dim",
            ));
        }
        if let Some(i) = vectors.iter().position(|v| !v.is_finite()) {
            return Err(Error::config(
                format!("codebook value {i} (code {}) is {}", i / dim, vectors[i]),
                "the VQ model's weights are broken; retrain it or load an earlier checkpoint",
            ));
        }
        Ok(Codebook { vectors, dim })
    }

    /// The number of codes k.
    pub fn codes(&self) -> usize {
        self.vectors.len() / self.dim
    }

    /// The size of each code.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Code `i`.
    pub fn vector(&self, i: usize) -> &[f32] {
        &self.vectors[i * self.dim..(i + 1) * self.dim]
    }

    /// The index of the code nearest to `v` in Euclidean distance (the lowest index on a tie).
    pub fn nearest(&self, v: &[f32]) -> usize {
        assert_eq!(
            v.len(),
            self.dim,
            "nearest: a vector of {} values for codes of {}",
            v.len(),
            self.dim
        );
        let distance = |code: &[f32]| code.iter().zip(v).map(|(c, x)| (c - x) * (c - x)).sum::<f32>();
        (0..self.codes())
            .map(|i| (i, distance(self.vector(i))))
            // A NaN distance (a NaN input) never wins, so the answer is still a valid code.
            .fold((0, f32::INFINITY), |best, (i, d)| if d < best.1 { (i, d) } else { best })
            .0
    }

    /// Replaces every `dim`-sized slot of `plan` with its nearest code, in place, and returns the
    /// code indices, one per slot.
    ///
    /// # Panics
    /// If `plan.len()` is not a multiple of the code size: a shape bug in the caller.
    pub fn snap(&self, plan: &mut [f32]) -> Vec<usize> {
        assert!(
            plan.len().is_multiple_of(self.dim),
            "snap: {} values do not split into slots of {}",
            plan.len(),
            self.dim
        );
        plan.chunks_mut(self.dim)
            .map(|slot| {
                let i = self.nearest(slot);
                slot.copy_from_slice(self.vector(i));
                i
            })
            .collect()
    }

    /// The vectors of `indices`, concatenated: `[indices.len(), dim]`. Turns code sequences from
    /// [`code_sequences`] into plans a world model can roll out.
    pub fn gather(&self, indices: &[usize]) -> Vec<f32> {
        indices.iter().flat_map(|&i| self.vector(i)).copied().collect()
    }
}

/// Every sequence of `slots` code indices from `0..codes`, in lexicographic order (the last slot
/// changes fastest), when there are at most `limit` of them: exhaustive search is only worth it
/// for small codebooks (VQSkills' antmaze: 16⁴ = 65,536).
pub fn code_sequences(codes: usize, slots: usize, limit: usize) -> Result<CodeSequences> {
    if codes == 0 || slots == 0 {
        return Err(Error::config(
            format!("cannot enumerate sequences of {slots} slots over {codes} codes"),
            "use a codebook with at least one code and plans with at least one slot",
        ));
    }
    let total = u32::try_from(slots).ok().and_then(|s| codes.checked_pow(s));
    match total {
        Some(total) if total <= limit => Ok(CodeSequences {
            codes,
            next: Some(vec![0; slots]),
            remaining: total,
        }),
        _ => Err(Error::config(
            format!("{codes}^{slots} code sequences exceed the exhaustive-search limit of {limit}"),
            "plan with CEM and snapping instead, or use fewer codes or slots",
        )),
    }
}

/// The iterator of [`code_sequences`].
#[derive(Debug, Clone)]
pub struct CodeSequences {
    codes: usize,
    next: Option<Vec<usize>>,
    remaining: usize,
}

impl Iterator for CodeSequences {
    type Item = Vec<usize>;

    fn next(&mut self) -> Option<Vec<usize>> {
        let current = self.next.take()?;
        self.remaining -= 1;
        // Odometer: bump the last slot, carrying into earlier ones; after the last sequence stop.
        let mut following = current.clone();
        if let Some(slot) = following.iter().rposition(|&i| i + 1 < self.codes) {
            following[slot] += 1;
            following[slot + 1..].iter_mut().for_each(|i| *i = 0);
            self.next = Some(following);
        }
        Some(current)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (self.remaining, Some(self.remaining))
    }
}

impl ExactSizeIterator for CodeSequences {}
