//! Seeded randomness.
//!
//! Candle's CPU RNG cannot be seeded, so every random number in `nlbac`
//! (initial weights, exploration noise, replay indices, env resets) is drawn
//! from a [`SeedRng`] that the caller owns and seeds. `SeedRng` is ChaCha12,
//! the generator behind `rand::rngs::StdRng` (`StdRng::seed_from_u64(s)` and
//! `SeedRng::seed_from_u64(s)` produce the same stream); we name the concrete
//! type because its state must be serialisable for bit-exact resumption
//! (rand_chacha's serde, [`stored`]).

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

/// Serde for a [`SeedRng`] field of a checkpoint's state, used as
/// `#[serde(with = "crate::rng::stored")]`.
///
/// It writes rand_chacha's own serde form, `{"seed": [32 bytes], "stream":
/// u64, "word_pos": u128}` (as JSON inside a checkpoint, whose state is a
/// `serde_json::Value`: a word position past `u64::MAX`, 2^64 words drawn,
/// cannot be written). It reads that form, and the hex form that checkpoints
/// written before it hold (`{"seed": "64 hex digits", "stream": u64,
/// "word_pos": "decimal"}`); both restore the generator exactly, so a resumed
/// run continues the stream where it stopped.
pub mod stored {
    use rand::SeedableRng;
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    use serde_json::Value;

    use super::SeedRng;

    /// rand_chacha's serde form of `rng`.
    pub fn serialize<S: Serializer>(rng: &SeedRng, s: S) -> Result<S::Ok, S::Error> {
        rng.serialize(s)
    }

    /// The generator of either form (see [the module](self)); errors start
    /// with "RNG state:".
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<SeedRng, D::Error> {
        let v = Value::deserialize(d)?;
        let rng = if v.get("seed").is_some_and(Value::is_string) { from_hex_form(&v) } else { crate::util::from_json_value(&v) };
        rng.map_err(|e| D::Error::custom(format!("RNG state: {e}")))
    }

    /// The hex form's generator (the seed as 64 hex digits, the word position
    /// as a decimal string).
    fn from_hex_form(v: &Value) -> Result<SeedRng, String> {
        #[derive(Deserialize)]
        struct HexForm {
            seed: String,
            stream: u64,
            word_pos: String,
        }
        let h: HexForm = crate::util::from_json_value(v)?;
        if h.seed.len() != 64 || !h.seed.is_ascii() {
            return Err("`seed` is not 64 hex digits".into());
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&h.seed[2 * i..2 * i + 2], 16).map_err(|_| "`seed` is not hex")?;
        }
        let mut rng = SeedRng::from_seed(seed);
        rng.set_stream(h.stream);
        rng.set_word_pos(h.word_pos.parse().map_err(|_| format!("`word_pos` {:?} is not a decimal number", h.word_pos))?);
        Ok(rng)
    }
}
