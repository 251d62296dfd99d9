//! Planning in latent-skill space: the cross-entropy method over whitened skill sequences
//! ([`cem`], OPOSM and VQSkills) and the codebook operations discrete skills plan with ([`snap`]).
//! Nothing here knows about neural nets: a planner sees plans as numbers and a cost callback.

pub mod cem;
pub mod snap;

pub use cem::{Cem, CemConfig, Plan};
pub use snap::{CodeSequences, Codebook, code_sequences};
