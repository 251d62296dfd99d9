//! skillrl: offline reinforcement learning with latent skill models.
//!
//! The crate follows the thesis' pipeline (see `DESIGN.md` in the shared docs): datasets in
//! [`data`], environments and the D4RL score in [`env`], policies in [`policy`], and evaluation
//! in [`eval`].

pub mod data;
pub mod diffusion;
pub mod env;
pub mod error;
pub mod eval;
pub mod experiment;
pub mod figures;
pub mod fsio;
pub mod malloc;
pub mod nn;
pub mod pipeline;
pub mod plan;
pub mod plot;
pub mod policy;
pub mod preset;
pub mod q;
pub mod report;
pub mod rng;
pub mod run;
pub mod skill;
pub mod study;
pub mod train;

pub use error::{Error, Result};
