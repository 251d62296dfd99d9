//! Seeding. Every random draw in skillrl flows from a `u64` seed through [`seeded`] or
//! [`stream`], so a run is reproducible from its config alone.
//!
//! Independent streams (one per evaluation episode, say) come from [`stream`], which keys
//! ChaCha's 64-bit stream id: episode `k` draws the same numbers whatever the batch size.

use rand::SeedableRng;
pub use rand_chacha::ChaCha8Rng as Rng;

/// The generator for `seed`.
pub fn seeded(seed: u64) -> Rng {
    Rng::seed_from_u64(seed)
}

/// Stream `id` of the generator for `seed`: independent of every other stream of the same seed.
pub fn stream(seed: u64, id: u64) -> Rng {
    let mut rng = seeded(seed);
    rng.set_stream(id);
    rng
}

/// Distinct purposes that draw from the same user seed get distinct tags, so that e.g. the
/// environment's resets and the policy's noise never share numbers.
pub mod tag {
    /// Environment resets and goals.
    pub const ENV: u64 = 0x656e_7600;
    /// Policy randomness (exploration noise, waypoint jitter, latent sampling).
    pub const POLICY: u64 = 0x706f_6c00;
    /// Data collection (action noise, random goals).
    pub const COLLECT: u64 = 0x636f_6c00;
    /// Parameter initialisation.
    pub const INIT: u64 = 0x696e_6900;
    /// Batch order in training.
    pub const SHUFFLE: u64 = 0x7368_7500;
    /// Training noise (reparameterisation, diffusion noise).
    pub const NOISE: u64 = 0x6e6f_6900;
    /// Validation noise.
    pub const VALIDATION: u64 = 0x7661_6c00;
    /// Train/validation split.
    pub const SPLIT: u64 = 0x7370_6c00;
    /// Draws from a diffusion prior at decision time.
    pub const PRIOR: u64 = 0x7072_6900;
    /// End-of-epoch work of a training objective (VQSkills' dead-code re-seeding).
    pub const EPOCH: u64 = 0x6570_6f00;
}

/// The seed for purpose `tag` of user seed `seed`.
pub fn derive(seed: u64, tag: u64) -> u64 {
    // SplitMix64 finaliser: decorrelates nearby seeds and tags.
    let mut z = seed ^ tag.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
