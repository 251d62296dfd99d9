//! The batch-constrained TD target over a latent support set (thesis Alg. 3 line 10, eq. 4.4;
//! reference-spec.md §5.3, §5.5).
//!
//! For a transition (s, z, R, s') with in-chunk discounted reward R = Σ_{k<H} γ^k r_k, bootstrap
//! discount γ_eff (γ^H for a full window; a slice per sample, so a shorter window can carry its
//! own), done flag d and a support set {z_1..z_n} drawn from the latent prior p(z | s'):
//!
//! - [`TargetRule::MaxMin`] (the thesis): y = R + γ_eff·(1 − d)·max_k min_j Q_j^targ(s', z_k),
//!   one target shared by both nets.
//! - [`TargetRule::Reference`] (the code's double-Q): for net j, k* = argmax_k Q_{1−j}^targ(s', z_k)
//!   under the *other* target net, and y_j = R + γ_eff·(1 − d)·min(Q_0^targ, Q_1^targ)(s', z_k*).
//!
//! The argmax is taken only over the n given latents, so the bootstrap never evaluates a latent
//! outside the prior's support: that is what makes the Q-learning batch-constrained. The
//! computation runs on host slices of the target nets' scores: a B×n readback is cheap, and the
//! argmax indices come back exactly for diagnostics and tests.

use serde::{Deserialize, Serialize};

/// How the support set's scores become a bootstrap value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetRule {
    /// max over the support of the min over both target nets (thesis Alg. 3), shared target.
    #[default]
    MaxMin,
    /// Double-Q: the argmax under the other target net, the value the min of both at that
    /// latent (the reference code), one target per net.
    Reference,
}

/// The targets of one batch.
#[derive(Debug, Clone, PartialEq)]
pub struct SupportTargets {
    /// `y[j][i]`: the target of sample i for net j (equal for both nets under MaxMin).
    pub y: [Vec<f32>; 2],
    /// `argmax[j][i]`: the support index (0..n) the bootstrap of net j used for sample i. Computed
    /// for done samples too, though their target does not use it. Ties go to the lowest index.
    pub argmax: [Vec<usize>; 2],
}

/// The TD targets of a batch of B samples from the target nets' scores on the support sets:
/// `q_targ[j]` is Q_j^targ(s'_i, z_ik) row-major `[B, n]`. `rewards`, `discounts` and `dones`
/// have B entries each. A done sample's target is its reward alone, whatever the scores (its
/// next state is a stand-in; reference-spec §9 item 6, `data::chunks`).
///
/// # Panics
/// On inconsistent lengths or n = 0 (a caller bug; the learner checks its batch first).
pub fn support_targets(
    rule: TargetRule,
    q_targ: [&[f32]; 2],
    n: usize,
    rewards: &[f32],
    discounts: &[f32],
    dones: &[bool],
) -> SupportTargets {
    let b = rewards.len();
    assert!(
        n > 0 && discounts.len() == b && dones.len() == b && q_targ.iter().all(|q| q.len() == b * n),
        "support_targets: {b} rewards, {} discounts, {} dones, scores of {} and {} for n = {n}",
        discounts.len(),
        dones.len(),
        q_targ[0].len(),
        q_targ[1].len()
    );
    let mut y = [Vec::with_capacity(b), Vec::with_capacity(b)];
    let mut argmax = [Vec::with_capacity(b), Vec::with_capacity(b)];
    for i in 0..b {
        let row = |j: usize| &q_targ[j][i * n..(i + 1) * n];
        let (q0, q1) = (row(0), row(1));
        let min_at = |k: usize| q0[k].min(q1[k]);
        let (k0, k1, v0, v1) = match rule {
            TargetRule::MaxMin => {
                let k = first_argmax((0..n).map(min_at));
                (k, k, min_at(k), min_at(k))
            }
            TargetRule::Reference => {
                // Net 0 bootstraps at the latent target net 1 likes best, and vice versa.
                let k0 = first_argmax(q1.iter().copied());
                let k1 = first_argmax(q0.iter().copied());
                (k0, k1, min_at(k0), min_at(k1))
            }
        };
        let target = |v: f32| {
            if dones[i] {
                rewards[i]
            } else {
                (f64::from(rewards[i]) + f64::from(discounts[i]) * f64::from(v)) as f32
            }
        };
        y[0].push(target(v0));
        y[1].push(target(v1));
        argmax[0].push(k0);
        argmax[1].push(k1);
    }
    SupportTargets { y, argmax }
}

/// Index of the largest value; the first on ties. A NaN is never larger, so a row of NaN gives
/// index 0, whose NaN value then propagates into the target (and the learner's divergence check).
pub(crate) fn first_argmax(values: impl Iterator<Item = f32>) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (k, v) in values.enumerate() {
        if v > best.1 {
            best = (k, v);
        }
    }
    best.0
}
