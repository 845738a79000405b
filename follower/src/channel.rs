//! Each follower's receive channel: AWGN, or Rayleigh block fading with a known channel.
//!
//! Symbols are complex with average power 1 (P = 1). SNR is per complex symbol:
//! noise n ~ CN(0, 10^(-SNR/10)), i.e. each real component has variance 1/(2 * 10^(SNR/10)).
//! Rayleigh: one h ~ CN(0, 1) per frame (block fading: a frame is far shorter than the
//! channel's coherence time at UAV speeds), y = h x + n; the receiver knows h (pilots) and
//! equalises by zero forcing, x^ = y / h. Each follower draws from its own seeded generator.

use ipc_types::config::ChannelKind;
use nalgebra::Complex;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A seeded channel at a fixed SNR.
#[derive(Debug, Clone)]
pub struct Channel {
    kind: ChannelKind,
    snr_db: f64,
    rng: ChaCha8Rng,
}

impl Channel {
    /// A channel of `kind` at `snr_db`, noise drawn from `seed`.
    pub fn new(kind: ChannelKind, snr_db: f64, seed: u64) -> Self {
        Self {
            kind,
            snr_db,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The channel model.
    pub fn kind(&self) -> ChannelKind {
        self.kind
    }

    /// SNR per complex symbol in dB.
    pub fn snr_db(&self) -> f64 {
        self.snr_db
    }

    /// Noise variance per complex symbol before equalisation, N0 = 10^(-SNR/10).
    pub fn noise_variance(&self) -> f64 {
        10f64.powf(-self.snr_db / 10.0)
    }

    /// Noise standard deviation per real component.
    pub fn noise_sigma(&self) -> f64 {
        (1.0 / (2.0 * 10f64.powf(self.snr_db / 10.0))).sqrt()
    }

    fn gaussian(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    /// Sends one frame of symbols; returns the equalised received symbols and the fading
    /// coefficient of the frame (1 for AWGN).
    pub fn transmit(&mut self, x: &[Complex<f64>]) -> (Vec<Complex<f64>>, Complex<f64>) {
        let (noise, h) = self.equalised_noise(x.len());
        (x.iter().zip(&noise).map(|(xi, n)| xi + n).collect(), h)
    }

    /// The noise of one frame of `n` symbols as the receiver sees it after equalisation:
    /// y / h = x + n / h, so the whole channel is additive given the frame. Returns the
    /// noise and the frame's fading coefficient. Training adds this to its tensors, which
    /// keeps the channel differentiable with respect to the transmitted symbols.
    pub fn equalised_noise(&mut self, n: usize) -> (Vec<Complex<f64>>, Complex<f64>) {
        let h = match self.kind {
            ChannelKind::Awgn => Complex::new(1.0, 0.0),
            ChannelKind::Rayleigh => {
                let s = std::f64::consts::FRAC_1_SQRT_2;
                Complex::new(self.gaussian() * s, self.gaussian() * s)
            }
        };
        let sigma = self.noise_sigma();
        let noise = (0..n)
            .map(|_| Complex::new(self.gaussian() * sigma, self.gaussian() * sigma) / h)
            .collect();
        (noise, h)
    }

    /// [`Self::equalised_noise`] for a frame of `n_real` real values (pairs are the real
    /// and imaginary parts of one symbol), interleaved as the values are.
    pub fn equalised_noise_real(&mut self, n_real: usize) -> Vec<f32> {
        let (noise, _) = self.equalised_noise(n_real.div_ceil(2));
        noise
            .iter()
            .flat_map(|c| [c.re as f32, c.im as f32])
            .take(n_real)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measured_awgn_snr_matches_the_requested_one() {
        for snr in [-5.0, 0.0, 5.0, 12.0] {
            let mut ch = Channel::new(ChannelKind::Awgn, snr, 3);
            let x: Vec<Complex<f64>> = (0..200_000)
                .map(|i| {
                    if i % 2 == 0 {
                        Complex::new(1.0, 0.0)
                    } else {
                        Complex::new(0.0, -1.0)
                    }
                })
                .collect();
            let (y, h) = ch.transmit(&x);
            assert_eq!(h, Complex::new(1.0, 0.0));
            let noise: f64 = x
                .iter()
                .zip(&y)
                .map(|(a, b)| (b - a).norm_sqr())
                .sum::<f64>()
                / x.len() as f64;
            let measured = 10.0 * (1.0 / noise).log10();
            assert!(
                (measured - snr).abs() < 0.05,
                "asked {snr} dB, measured {measured:.3}"
            );
        }
    }

    #[test]
    fn rayleigh_fades_per_frame_with_unit_mean_power() {
        let mut ch = Channel::new(ChannelKind::Rayleigh, 100.0, 5);
        let x = vec![Complex::new(1.0, 0.0); 4];
        let mut power = 0.0;
        let frames = 20_000;
        for _ in 0..frames {
            let (y, h) = ch.transmit(&x);
            power += h.norm_sqr();
            // At 100 dB the equaliser gives back x.
            assert!(y
                .iter()
                .all(|v| (v - Complex::new(1.0, 0.0)).norm() < 1e-3 / h.norm().max(1e-3)));
        }
        let mean = power / frames as f64;
        assert!((mean - 1.0).abs() < 0.03, "E|h|^2 = {mean}");
    }

    #[test]
    fn seeds_make_receivers_independent_and_reproducible() {
        let x = vec![Complex::new(1.0, 0.0); 8];
        let a = Channel::new(ChannelKind::Awgn, 0.0, 1).transmit(&x).0;
        let b = Channel::new(ChannelKind::Awgn, 0.0, 1).transmit(&x).0;
        let c = Channel::new(ChannelKind::Awgn, 0.0, 2).transmit(&x).0;
        assert_eq!(a, b);
        assert_ne!(a, c);
    }
}
