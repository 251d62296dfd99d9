//! A sum tree: fixed-capacity leaf priorities with O(log N) update and prefix-sum search, the
//! structure behind proportional prioritized replay (Schaul et al. 2016).
//!
//! The tree is a complete binary tree over the next power of two ≥ the capacity, stored as an
//! array (node k has children 2k and 2k+1, the root is node 1, leaf i is node `width + i`).
//! Padding leaves hold 0 and are never returned. Every inner node is recomputed as the sum of its
//! two children, never patched by a difference, so rounding errors do not accumulate over
//! millions of updates: the total is always the exact f64 sum of its children.

use rand::RngExt;

use crate::rng::Rng;

/// Priorities of `capacity` items, with their running sums.
#[derive(Debug, Clone, PartialEq)]
pub struct SumTree {
    capacity: usize,
    /// Leaves start here (a power of two).
    width: usize,
    /// `nodes[0]` is unused; `nodes[1]` is the root.
    nodes: Vec<f64>,
}

impl SumTree {
    /// `capacity` items, all of priority 0.
    ///
    /// # Panics
    /// If `capacity` is 0.
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "SumTree::new: capacity must be at least 1");
        let width = capacity.next_power_of_two();
        SumTree {
            capacity,
            width,
            nodes: vec![0.0; 2 * width],
        }
    }

    /// A tree holding `priorities` (item i has priority `priorities[i]`), built in O(N).
    ///
    /// # Panics
    /// If `priorities` is empty, or a priority is negative or not finite.
    pub fn from_priorities(priorities: &[f64]) -> Self {
        let mut tree = SumTree::new(priorities.len());
        for (i, &p) in priorities.iter().enumerate() {
            check_priority(i, p);
            tree.nodes[tree.width + i] = p;
        }
        for k in (1..tree.width).rev() {
            tree.nodes[k] = tree.nodes[2 * k] + tree.nodes[2 * k + 1];
        }
        tree
    }

    /// Number of items.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Sum of all priorities.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// Priority of item `i`.
    pub fn get(&self, i: usize) -> f64 {
        assert!(
            i < self.capacity,
            "SumTree::get: item {i} out of range (capacity {})",
            self.capacity
        );
        self.nodes[self.width + i]
    }

    /// Sets the priority of item `i` in O(log N).
    ///
    /// # Panics
    /// If `i` is out of range or `priority` is negative or not finite: a priority is computed by
    /// the caller, and a NaN in the tree would silently corrupt every later draw.
    pub fn set(&mut self, i: usize, priority: f64) {
        assert!(
            i < self.capacity,
            "SumTree::set: item {i} out of range (capacity {})",
            self.capacity
        );
        check_priority(i, priority);
        let mut k = self.width + i;
        self.nodes[k] = priority;
        while k > 1 {
            k /= 2;
            self.nodes[k] = self.nodes[2 * k] + self.nodes[2 * k + 1];
        }
    }

    /// The item whose cumulative range contains `prefix`: the smallest i with
    /// `prefix < p_0 + … + p_i`, in O(log N). Items of priority 0 are never returned, and a
    /// `prefix` at or beyond the total (which rounding can produce) gives the last item of
    /// positive priority.
    ///
    /// # Panics
    /// If the total is 0 (there is nothing to find).
    pub fn find(&self, prefix: f64) -> usize {
        assert!(self.total() > 0.0, "SumTree::find: every priority is 0");
        let mut prefix = prefix.max(0.0);
        let mut k = 1;
        while k < self.width {
            let left = self.nodes[2 * k];
            // Go right when the prefix is past the left subtree, unless the right one is empty:
            // that keeps a prefix ≥ total (rounding) off the zero padding.
            if prefix < left || self.nodes[2 * k + 1] == 0.0 {
                k *= 2;
            } else {
                prefix -= left;
                k = 2 * k + 1;
            }
        }
        k - self.width
    }

    /// A stratified batch of `batch` items (Schaul et al. 2016): the total is cut into `batch`
    /// equal segments and one prefix is drawn uniformly inside each. Every draw still picks an
    /// item with probability proportional to its priority (averaged over the segments), but a
    /// batch covers the whole range, with less variance than `batch` independent draws. Items can
    /// repeat.
    pub fn sample_stratified(&self, batch: usize, rng: &mut Rng) -> Vec<usize> {
        let segment = self.total() / batch as f64;
        (0..batch)
            .map(|k| {
                let u: f64 = rng.random();
                self.find((k as f64 + u) * segment)
            })
            .collect()
    }
}

fn check_priority(i: usize, p: f64) {
    assert!(
        p.is_finite() && p >= 0.0,
        "SumTree: priority of item {i} must be finite and ≥ 0, got {p}"
    );
}
