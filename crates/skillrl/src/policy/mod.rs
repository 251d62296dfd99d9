//! Policies: anything that maps a batch of observations to a batch of actions.
//!
//! The evaluator runs episodes in lockstep, so a policy always sees the whole batch at once; a
//! neural policy turns that into one forward pass. Each episode of a batch has its own random
//! stream, handed over in [`Policy::reset`], so an episode's draws do not depend on which other
//! episodes share its batch.

pub mod bc;
mod expert;
mod latent_loop;
pub mod ldcp;
pub mod ldcq;
pub mod ldgc;
pub mod oposm;
mod random;
pub mod skill_bc;
pub mod vq_plan;

pub use bc::BcPolicy;
pub use expert::ExpertPolicy;
pub use ldcq::{LdcqPolicy, Proposal};
pub use oposm::{OposmConfig, OposmPolicy};
pub use random::RandomPolicy;
pub use skill_bc::{Decode, SkillBcPolicy, SkillPolicyConfig};
pub use vq_plan::{VqCemConfig, VqCemPolicy, VqSearchConfig, VqSearchPolicy};

use crate::error::Result;

/// A batched policy.
pub trait Policy {
    /// A short name for reports.
    fn name(&self) -> String;
    /// Starts `seeds.len()` new episodes; episode k draws its randomness from `seeds[k]`.
    fn reset(&mut self, seeds: &[u64]);
    /// Writes one action per episode for the observations of the current batch.
    /// `obs` is `n × obs_dim` and `actions` is `n × act_dim`, row-major, with n from `reset`.
    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()>;
}
