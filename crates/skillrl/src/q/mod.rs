//! Latent diffusion-constrained Q-learning, LDCQ (thesis §4.3.2, Alg. 3; reference-spec.md §5):
//! Q(s, z) over skill latents, trained with TD targets whose argmax runs only over latents the
//! diffusion prior proposes at the next state (the batch constraint), with clipped double Q and
//! prioritized replay.
//!
//! - [`sum_tree`]: the O(log N) priority structure;
//! - [`replay`]: prioritized (or uniform) replay over chunk indices, with importance weights;
//! - [`network`]: the Q-networks and their support-set scoring;
//! - [`target`]: the support-set TD target (thesis max-min, or the reference's double-Q);
//! - [`learner`]: two online nets, two Polyak targets, one update, save/resume;
//! - [`support`]: the latent support sets at every chunk's s_{t+H}, drawn once and stored (f16);
//! - [`stage`]: the Q-learning stage: transitions from chunks, the PER loop, checkpoints.
//!
//! One update, as [`stage::train_q`] drives it: `replay.sample` → gather a [`QBatch`] (support
//! sets from the prior at each s_{t+H}) → [`QLearner::update`] → `replay.update(indices, td0, td1)`.

pub mod learner;
pub mod network;
pub mod replay;
pub mod stage;
pub mod sum_tree;
pub mod support;
pub mod target;

pub use learner::{QBatch, QLearner, QLearnerConfig, QUpdate};
pub use network::{HostQNet, QArch, QNet, QNetConfig};
pub use replay::{PriorityKind, Replay, ReplayConfig};
pub use stage::{QStageConfig, TerminalRule, build_support, train_q, trained_learner};
pub use sum_tree::SumTree;
pub use support::{Anchor, SupportConfig, SupportProgress, SupportSet, SupportSource};
pub use target::{SupportTargets, TargetRule, support_targets};
