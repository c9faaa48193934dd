//! SplitMix64 (Steele, Lea and Flood, 2014): small, fast, and the same bits on every machine and
//! at any thread count, which is what the pipeline's determinism needs from randomness. Every
//! crate draws from this one generator; each user mixes its seed with its own constant (so that
//! streams of equal seeds differ between uses) and keeps that constant, since changing it would
//! change every artifact made from the stream.

/// The generator's state: a Weyl sequence, scrambled on output.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator whose next output is the scrambled `state + γ`.
    pub const fn from_state(state: u64) -> SplitMix64 {
        SplitMix64(state)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [0, 1) with 24 random bits (every value exact in f32).
    pub fn uniform_f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32) / ((1u64 << 24) as f32)
    }

    /// In 0..n (n = 0 is taken as 1); the modulo bias is below n / 2⁶⁴.
    pub fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n.max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_matches_the_reference_splitmix64() {
        // The first outputs for state 1234567, as Vigna's splitmix64.c computes them (the
        // Rosetta Code task's test vector; checked with an independent Python transcription).
        let mut r = SplitMix64::from_state(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
        assert_eq!(r.next_u64(), 9817491932198370423);
    }

    #[test]
    fn uniforms_stay_in_the_unit_interval_and_fill_it() {
        let mut r = SplitMix64::from_state(7);
        let xs: Vec<f64> = (0..10_000).map(|_| r.uniform_f64()).collect();
        assert!(xs.iter().all(|&x| (0.0..1.0).contains(&x)));
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
        assert!((0..1000).all(|_| (0.0..1.0).contains(&r.uniform_f32())));
        assert!((0..1000).all(|_| r.below(6) < 6));
    }
}
