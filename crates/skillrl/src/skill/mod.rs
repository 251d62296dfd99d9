//! Skill models: the β-VAE over H-step skills with its world model (thesis §3.3, §4.3.1), and
//! VQSkills' vector-quantised skill model (thesis §3.4).

pub mod train;
mod vae;
mod vq;
pub mod vq_train;
pub mod world_model;

pub use vae::{DecoderKind, Encoder, PolicyDecoder, Pooling, SkillVae, SkillVaeConfig, VaeLoss};
pub use vq::{CodeUsage, Quantized, VqLoss, VqSkillConfig, VqSkillModel, VqTerms, vq_terms};
pub use world_model::WorldModel;

pub(crate) use vq::indices;
