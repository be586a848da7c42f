//! Seeded, portable standard-normal streams for Thompson sampling.

use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// A standard-normal stream whose position can be exported exactly.
///
/// ChaCha20 gives the same words on every platform, and the stream is saved
/// as (seed, stream, word position), so an imported run continues with the
/// very next draw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(into = "StreamPosition", from = "StreamPosition")]
pub struct NormalStream {
    rng: ChaCha20Rng,
}

/// The serialised form of a [`NormalStream`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
struct StreamPosition {
    seed: [u8; 32],
    stream: u64,
    word_hi: u64,
    word_lo: u64,
}

impl NormalStream {
    /// Stream number `stream` of the run seeded with `seed`.
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut rng = ChaCha20Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        NormalStream { rng }
    }

    /// Appends `count` draws of N(0, 1).
    pub fn draw(&mut self, count: usize) -> Vec<f64> {
        (0..count)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect()
    }
}

impl From<NormalStream> for StreamPosition {
    fn from(s: NormalStream) -> Self {
        let word = s.rng.get_word_pos();
        StreamPosition {
            seed: s.rng.get_seed(),
            stream: s.rng.get_stream(),
            word_hi: (word >> 64) as u64,
            word_lo: word as u64,
        }
    }
}

impl From<StreamPosition> for NormalStream {
    fn from(p: StreamPosition) -> Self {
        let mut rng = ChaCha20Rng::from_seed(p.seed);
        rng.set_stream(p.stream);
        rng.set_word_pos((u128::from(p.word_hi) << 64) | u128::from(p.word_lo));
        NormalStream { rng }
    }
}
