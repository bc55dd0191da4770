//! Seeded randomness.
//!
//! Candle's CPU RNG cannot be seeded, so every random number in `nlbac`
//! (initial weights, exploration noise, replay indices, env resets) is drawn
//! from a [`SeedRng`] that the caller owns and seeds. `SeedRng` is ChaCha12,
//! the generator behind `rand::rngs::StdRng` (`StdRng::seed_from_u64(s)` and
//! `SeedRng::seed_from_u64(s)` produce the same stream); we name the concrete
//! type because its state must be serialisable for bit-exact resumption.

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

/// The crate's seeded generator (ChaCha12, serialisable with serde).
pub type SeedRng = rand_chacha::ChaCha12Rng;

/// A generator seeded from a 64-bit seed.
pub fn seeded(seed: u64) -> SeedRng {
    SeedRng::seed_from_u64(seed)
}

/// `n` independent standard-normal f32 draws.
pub fn standard_normal_f32(rng: &mut SeedRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
}

/// `n` independent draws uniform in `[low, high)` (f64).
pub fn uniform_f64(rng: &mut SeedRng, n: usize, low: f64, high: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(low..high)).collect()
}
