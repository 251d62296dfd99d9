//! Skill models: the β-VAE over H-step skills with its world model (thesis §3.3, §4.3.1).

pub mod train;
mod vae;
pub mod world_model;

pub use vae::{DecoderKind, Pooling, SkillVae, SkillVaeConfig, VaeLoss};
pub use world_model::WorldModel;
