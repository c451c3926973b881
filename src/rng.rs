//! Random numbers.
//!
//! The swarm draws from a counter-based generator (README, the swarm) so that the CPU and
//! the GPU draw the same numbers: a 32-bit PCG hash (Jarzynski & Olano, "Hash
//! Functions for GPU Rendering", JCGT 9(3), 2020) chained over
//! `(seed, phase, particle, iteration, dimension)`, and `u = (h >> 8) · 2^-24`,
//! which is exact in f32 and f64. The simulator, which only runs on the CPU,
//! uses SplitMix64 streams.

/// The PCG-RXS-M-XS 32-bit hash of Jarzynski & Olano (their `pcg`).
#[inline]
pub fn pcg_hash(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

/// The swarm's hash of a draw's coordinates: each coordinate is xor-ed into the
/// hash of the ones before it and hashed again. `shaders/pso.wgsl` must match.
#[inline]
pub fn swarm_hash(seed: u32, phase: u32, particle: u32, iteration: u32, dimension: u32) -> u32 {
    let h = pcg_hash(seed);
    let h = pcg_hash(h ^ phase);
    let h = pcg_hash(h ^ particle);
    let h = pcg_hash(h ^ iteration);
    pcg_hash(h ^ dimension)
}

/// A uniform draw in `[0, 1)` with 24 bits: exact in f32.
#[inline]
pub fn swarm_uniform(seed: u32, phase: u32, particle: u32, iteration: u32, dimension: u32) -> f32 {
    (swarm_hash(seed, phase, particle, iteration, dimension) >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Folds a 64-bit user seed into the swarm's 32-bit seed.
pub fn fold_seed(seed: u64) -> u32 {
    (seed as u32) ^ ((seed >> 32) as u32)
}

/// SplitMix64 (Steele, Lea & Flood 2014): a small, fast, splittable stream.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// An independent stream for a named sub-task (frame, sequence, …).
    pub fn derive(seed: u64, tag: u64) -> Self {
        let mut s = SplitMix64::new(seed ^ tag.wrapping_mul(0xD1B5_4A32_D192_ED03));
        s.next_u64();
        s
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 53 bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// Two independent standard normals (Box–Muller).
    #[inline]
    pub fn normal_pair(&mut self) -> (f64, f64) {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        (r * c, r * s)
    }

    #[inline]
    pub fn normal(&mut self) -> f64 {
        self.normal_pair().0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pcg_hash_pinned_values() {
        // Pinned from an independent Python transcription of the paper's GLSL `pcg`:
        // a change here changes every swarm trajectory, CPU and GPU alike.
        assert_eq!(pcg_hash(0), 129_708_002);
        assert_eq!(pcg_hash(1), 2_831_084_092);
        assert_eq!(pcg_hash(12_345), 4_099_845_390);
    }

    #[test]
    fn uniform_is_in_unit_interval_and_well_spread() {
        let mut sum = 0.0f64;
        let n = 100_000u32;
        for i in 0..n {
            let u = swarm_uniform(7, 3, i % 50, i / 50, 1);
            assert!((0.0..1.0).contains(&u));
            sum += u as f64;
        }
        let mean = sum / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "mean {mean}");
    }

    #[test]
    fn every_coordinate_changes_the_draw() {
        let base = swarm_hash(1, 2, 3, 4, 5);
        assert_ne!(base, swarm_hash(0, 2, 3, 4, 5));
        assert_ne!(base, swarm_hash(1, 0, 3, 4, 5));
        assert_ne!(base, swarm_hash(1, 2, 0, 4, 5));
        assert_ne!(base, swarm_hash(1, 2, 3, 0, 5));
        assert_ne!(base, swarm_hash(1, 2, 3, 4, 0));
    }

    #[test]
    fn normals_have_unit_variance() {
        let mut r = SplitMix64::new(42);
        let n = 200_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let x = r.normal();
            s += x;
            s2 += x * x;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(
            mean.abs() < 0.01 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
    }
}
