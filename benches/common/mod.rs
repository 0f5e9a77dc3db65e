//! What the Rust benches share: a small deterministic generator for their fixed random weights.

/// Xorshift64; speed does not depend on what the weights are, only that every run gets the same.
pub struct Xorshift(pub u64);

impl Xorshift {
    /// Uniform in [−1, 1).
    pub fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}
