//! A small, fixed pseudo-random generator, so that the simulator's output is
//! byte-identical for a seed forever — independent of any crate's version.
//!
//! `xoshiro256++` seeded through SplitMix64; every (seed, robot, episode,
//! purpose) gets its own independent stream via [`Rng::derive`], so adding a
//! draw in one sensor model never shifts the randomness of another.

/// SplitMix64 step: the standard seeder for the xoshiro family.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
    spare_normal: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Rng {
        let mut sm = seed;
        let s = [splitmix64(&mut sm), splitmix64(&mut sm), splitmix64(&mut sm), splitmix64(&mut sm)];
        Rng { s, spare_normal: None }
    }

    /// An independent stream for a sub-purpose, keyed by a list of integers.
    pub fn derive(seed: u64, keys: &[u64]) -> Rng {
        let mut h = seed ^ 0x5445_4D55_5349_4D31; // "TEMUSIM1"
        for k in keys {
            let mut st = h ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            h = splitmix64(&mut st);
        }
        Rng::new(h)
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n); `n` must be > 0.
    pub fn below(&mut self, n: u64) -> u64 {
        // Multiply-shift: unbiased enough for n far below 2^64, and deterministic.
        ((self.next_u64() as u128 * n as u128) >> 64) as u64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }

    /// exp(N(0, sigma)): a positive multiplicative spread with median 1.
    pub fn lognormal(&mut self, sigma: f64) -> f64 {
        (sigma * self.normal()).exp()
    }

    /// Four cheap approximately-normal values with standard deviation 1 from
    /// one draw (Irwin–Hall of 3 uniforms per value): pixel noise, where a
    /// true Gaussian tail buys nothing and the cost is per pixel.
    pub fn pixel_noise4(&mut self) -> [f32; 4] {
        let a = self.next_u64();
        let b = self.next_u64();
        let c = self.next_u64();
        let mut out = [0f32; 4];
        for (i, o) in out.iter_mut().enumerate() {
            let sh = 16 * i as u32;
            let u = ((a >> sh) & 0xFFFF) + ((b >> sh) & 0xFFFF) + ((c >> sh) & 0xFFFF);
            // Sum of 3 U(0,1) has mean 1.5 and variance 1/4.
            *o = ((u as f32 / 65536.0) - 1.5) * 2.0;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map({
            let mut r = Rng::derive(7, &[1, 2]);
            move |_| r.next_u64()
        }).collect();
        let b: Vec<u64> = (0..4).map({
            let mut r = Rng::derive(7, &[1, 2]);
            move |_| r.next_u64()
        }).collect();
        let c: Vec<u64> = (0..4).map({
            let mut r = Rng::derive(7, &[2, 1]);
            move |_| r.next_u64()
        }).collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn normal_has_unit_moments() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
        let px: Vec<f32> = (0..n / 4).flat_map(|_| r.pixel_noise4()).collect();
        let pm = px.iter().sum::<f32>() / px.len() as f32;
        let pv = px.iter().map(|x| (x - pm).powi(2)).sum::<f32>() / px.len() as f32;
        assert!(pm.abs() < 0.01 && (pv - 1.0).abs() < 0.02, "pixel noise mean {pm} var {pv}");
    }
}
