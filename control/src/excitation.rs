//! A pseudo-random binary excitation: ±amplitude on each input, the same sequence in
//! every run, for closed-loop experiments whose recordings identify the plant.
//!
//! The sequence is that of a maximal-length 15-bit linear-feedback shift register
//! (taps 15 and 14, the primitive polynomial x¹⁵ + x¹⁴ + 1): it repeats after
//! 2¹⁵ − 1 = 32 767 samples and has as many +amplitude as −amplitude samples but one,
//! so its mean is ≈ 0 and its spectrum is flat up to half the sampling rate. Input j
//! takes bit j mod 15 of the register, the sequence delayed by j mod 15 samples.

use zmpc_proto::Excitation;

/// The register's start, any non-zero state.
const SEED: u16 = 0x5A5A & REGISTER_MASK;
const REGISTER_MASK: u16 = 0x7FFF;

/// The excitation of one run, advanced sample by sample.
#[derive(Debug, Clone)]
pub struct Prbs {
    amplitude: f64,
    register: u16,
    /// The sample the register stands at.
    sample: u64,
    values: Vec<f64>,
}

impl Prbs {
    /// The excitation `excitation` on `inputs` inputs.
    pub fn new(excitation: Excitation, inputs: usize) -> Self {
        let Excitation::Prbs { amplitude } = excitation;
        let mut prbs = Self {
            amplitude,
            register: SEED,
            sample: 0,
            values: vec![0.0; inputs],
        };
        prbs.fill();
        prbs
    }

    /// The excitation over sample `k`, one value per input. Samples are taken in
    /// increasing order; an earlier one restarts the sequence from sample 0.
    pub fn at(&mut self, k: u64) -> &[f64] {
        if k < self.sample {
            self.register = SEED;
            self.sample = 0;
        }
        while self.sample < k {
            let feedback = ((self.register >> 14) ^ (self.register >> 13)) & 1;
            self.register = ((self.register << 1) | feedback) & REGISTER_MASK;
            self.sample += 1;
        }
        self.fill();
        &self.values
    }

    fn fill(&mut self) {
        for (bit, value) in self.values.iter_mut().enumerate() {
            *value = if (self.register >> (bit % 15)) & 1 == 1 {
                self.amplitude
            } else {
                -self.amplitude
            };
        }
    }

    /// `u` with the excitation of sample `k` added.
    pub fn excite(&mut self, k: u64, u: &[f64]) -> Vec<f64> {
        u.iter().zip(self.at(k)).map(|(u, e)| u + e).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sequence_has_the_maximal_period_and_is_balanced() {
        let mut prbs = Prbs::new(Excitation::Prbs { amplitude: 2.0 }, 1);
        let first: Vec<f64> = (0..64).map(|k| prbs.at(k)[0]).collect();
        let period = 32_767u64;
        let mut sum = 0.0;
        let mut changes = 0;
        let mut last = prbs.at(0)[0];
        for k in 0..period {
            let value = prbs.at(k)[0];
            assert!(value == 2.0 || value == -2.0);
            sum += value;
            changes += usize::from(value != last);
            last = value;
        }
        // One more +A than −A (the all-ones state is in the cycle, the all-zeros not).
        assert_eq!(sum.abs(), 2.0);
        // A switch about every second sample.
        assert!((changes as f64 / period as f64 - 0.5).abs() < 0.01, "{changes}");
        let again: Vec<f64> = (period..period + 64).map(|k| prbs.at(k)[0]).collect();
        assert_eq!(again, first);
        // Going back restarts it.
        assert_eq!(prbs.at(3)[0], first[3]);
    }

    #[test]
    fn each_input_is_the_sequence_delayed() {
        let mut prbs = Prbs::new(Excitation::Prbs { amplitude: 1.0 }, 3);
        let rows: Vec<Vec<f64>> = (0..40).map(|k| prbs.at(k).to_vec()).collect();
        for k in 2..40 {
            assert_eq!(rows[k][1], rows[k - 1][0]);
            assert_eq!(rows[k][2], rows[k - 2][0]);
        }
        assert_eq!(prbs.excite(40, &[10.0, 10.0, 10.0]).len(), 3);
    }
}
