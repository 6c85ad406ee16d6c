//! Seeded, counter-based random numbers: the value of draw `index` on stream `stream`
//! depends on nothing else, so the policies compared in one run meet the identical losses,
//! delays, noise and outages, and a run replays bit for bit from its seed.
//!
//! The numbers are [`zmpc_control::Noise`]'s, one stream per kind of event.

use zmpc_control::Noise;

/// The streams of one run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Loss of the Measurement sent at sample k.
    UplinkLoss = 1,
    /// Loss of the Command answering it.
    DownlinkLoss,
    /// Jitter of the Measurement.
    UplinkJitter,
    /// Jitter of the Command.
    DownlinkJitter,
    /// Measurement noise, one draw per state and sample.
    Noise,
    /// Outage start times.
    Outage,
}

/// The random source of one seeded run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draws {
    noise: Noise,
}

impl Draws {
    /// The draws of run `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            noise: Noise::new(seed),
        }
    }

    /// A uniform number in [0, 1): draw `index` of `stream`.
    pub fn uniform(&self, stream: Stream, index: u64) -> f64 {
        self.noise.uniform(stream as u64, index)
    }

    /// A standard normal number: draw `index` of `stream`.
    pub fn normal(&self, stream: Stream, index: u64) -> f64 {
        self.noise.normal(stream as u64, index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_reproducible_and_roughly_uniform() {
        let draws = Draws::new(7);
        assert_eq!(draws.uniform(Stream::Noise, 3), Draws::new(7).uniform(Stream::Noise, 3));
        assert_ne!(draws.uniform(Stream::Noise, 3), Draws::new(8).uniform(Stream::Noise, 3));
        assert_ne!(draws.uniform(Stream::Noise, 3), draws.uniform(Stream::UplinkLoss, 3));
        let n = 100_000;
        let values: Vec<f64> = (0..n).map(|i| draws.uniform(Stream::UplinkLoss, i)).collect();
        assert!(values.iter().all(|u| (0.0..1.0).contains(u)));
        let mean = values.iter().sum::<f64>() / n as f64;
        let below_013 = values.iter().filter(|&&u| u < 0.13).count() as f64 / n as f64;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
        assert!((below_013 - 0.13).abs() < 0.005, "{below_013}");
        let normals: Vec<f64> = (0..n).map(|i| draws.normal(Stream::Noise, i)).collect();
        let mean = normals.iter().sum::<f64>() / n as f64;
        let variance = normals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.02 && (variance - 1.0).abs() < 0.02, "{mean} {variance}");
    }
}
