//! The per-sequence controls of ICT-4D (DESIGN section 10): timing fractions, asymmetry and
//! intensity, read off a sequence's motion, drawn from the training distribution by seed, and
//! summarised ([`ControlStats`]) for the landmark generators' conditioning and `/v1/model`.

use super::Profile;
use super::motion::{MotionConfig, MotionParams};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Number of control values a generator is conditioned on: onset, apex, offset, asymmetry,
/// intensity.
pub const N_CONTROLS: usize = 5;

/// Names of the control values, in conditioning order.
pub const CONTROL_NAMES: [&str; N_CONTROLS] = ["onset", "apex", "offset", "asymmetry", "intensity"];

/// Tolerance on the timing fractions' sum.
pub const TIMING_SUM_TOLERANCE: f32 = 1e-3;

/// Where the apex comes: fractions of the sequence that sum to 1. `onset` runs from frame 0
/// to the end of the rise, `apex` is the hold at full expression, `offset` the rest (the fall
/// and the rest after it; 0 for the `hold` profile, whose apex lasts to the end).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    pub onset: f32,
    pub apex: f32,
    pub offset: f32,
}

impl Timing {
    /// The time (0..1) of the middle of the apex: where the expression peaks.
    pub fn apex_centre(&self) -> f32 {
        self.onset + 0.5 * self.apex
    }

    /// Checks the fractions: finite, non-negative, onset and apex positive, summing to 1, and
    /// `offset` 0 for `hold`. The error names the offending part.
    pub fn validate(&self, profile: Profile) -> Result<(), String> {
        let parts = [self.onset, self.apex, self.offset];
        if parts.iter().any(|x| !x.is_finite() || *x < 0.0) {
            return Err(format!(
                "timing fractions must be finite and non-negative, got onset {}, apex {}, offset {}",
                self.onset, self.apex, self.offset
            ));
        }
        if self.onset <= 0.0 || self.apex <= 0.0 {
            return Err("timing: onset and apex must be positive".into());
        }
        let sum: f32 = parts.iter().sum();
        if (sum - 1.0).abs() > TIMING_SUM_TOLERANCE {
            return Err(format!(
                "timing fractions must sum to 1, got {sum} (onset {} + apex {} + offset {})",
                self.onset, self.apex, self.offset
            ));
        }
        if profile == Profile::Hold && self.offset != 0.0 {
            return Err("timing: profile `hold` ends at its apex, so its offset must be 0".into());
        }
        if profile == Profile::Return && self.offset <= 0.0 {
            return Err("timing: profile `return` needs a positive offset to return".into());
        }
        Ok(())
    }
}

/// One sequence's controls.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Controls {
    pub timing: Timing,
    /// -1..1: > 0 weakens the left (`_L`) side by this fraction, < 0 the right side.
    pub asymmetry: f32,
    /// Apex intensity multiplying the label's recipe.
    pub intensity: f32,
}

impl Controls {
    /// The controls a motion was drawn with: the rise's end, the hold and the rest as timing
    /// fractions (before the per-shape lags, which stay hidden), asymmetry and intensity.
    pub fn of_motion(m: &MotionParams) -> Self {
        let rise_end = m.onset[1];
        let timing = match m.offset {
            Some(off) => Timing {
                onset: rise_end,
                apex: off[0] - rise_end,
                offset: 1.0 - off[0],
            },
            None => Timing {
                onset: rise_end,
                apex: 1.0 - rise_end,
                offset: 0.0,
            },
        };
        Self {
            timing,
            asymmetry: m.asymmetry,
            intensity: m.intensity,
        }
    }

    /// Draws controls for `profile` from `config` (the training distribution) with `seed`: the
    /// same seed gives the same controls.
    pub fn draw(profile: Profile, config: &MotionConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x436f_6e74_726f_6c73);
        let (intensity, asymmetry, onset, offset) =
            super::motion::draw_controls(profile, config, &mut rng);
        let m = MotionParams {
            profile,
            intensity,
            asymmetry,
            onset,
            offset,
            tracks: Vec::new(),
        };
        Self::of_motion(&m)
    }

    /// Controls from values in conditioning order.
    pub fn from_array(v: [f32; N_CONTROLS]) -> Self {
        Self {
            timing: Timing {
                onset: v[0],
                apex: v[1],
                offset: v[2],
            },
            asymmetry: v[3],
            intensity: v[4],
        }
    }

    /// The values in conditioning order ([`CONTROL_NAMES`]).
    pub fn to_array(&self) -> [f32; N_CONTROLS] {
        [
            self.timing.onset,
            self.timing.apex,
            self.timing.offset,
            self.asymmetry,
            self.intensity,
        ]
    }
}

/// The training distribution of the controls, per profile: what a generator normalises its
/// conditioning by (mean controls give a zero input), what `/v1/model` reports, and what a seed
/// draws from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlStats {
    /// Per profile (return, hold): the mean of each control over the training sequences.
    pub mean: [[f32; N_CONTROLS]; 2],
    /// Per control: the standard deviation over all training sequences (at least 1e-3).
    pub scale: [f32; N_CONTROLS],
    /// Per profile: the smallest and largest value of each control seen in training.
    pub min: [[f32; N_CONTROLS]; 2],
    pub max: [[f32; N_CONTROLS]; 2],
    /// The distribution of the pure sequences, which a seed draws from.
    pub draw: MotionConfig,
}

impl ControlStats {
    /// The statistics of `samples` (profile, controls); `None` when a profile has none.
    pub fn from_samples(samples: &[(Profile, Controls)], draw: MotionConfig) -> Option<Self> {
        let mut sum = [[0f64; N_CONTROLS]; 2];
        let mut count = [0usize; 2];
        let mut min = [[f32::INFINITY; N_CONTROLS]; 2];
        let mut max = [[f32::NEG_INFINITY; N_CONTROLS]; 2];
        for (p, c) in samples {
            let k = p.index();
            count[k] += 1;
            for (j, v) in c.to_array().into_iter().enumerate() {
                sum[k][j] += v as f64;
                min[k][j] = min[k][j].min(v);
                max[k][j] = max[k][j].max(v);
            }
        }
        if count.contains(&0) {
            return None;
        }
        let mean = [0, 1].map(|k| sum[k].map(|s| (s / count[k] as f64) as f32));
        let mut var = [0f64; N_CONTROLS];
        for (p, c) in samples {
            for (j, v) in c.to_array().into_iter().enumerate() {
                var[j] += (v as f64 - mean[p.index()][j] as f64).powi(2);
            }
        }
        let n = samples.len() as f64;
        let scale = var.map(|v| ((v / n).sqrt() as f32).max(1e-3));
        Some(Self {
            mean,
            scale,
            min,
            max,
            draw,
        })
    }

    /// The mean controls of `profile`.
    pub fn mean_controls(&self, profile: Profile) -> Controls {
        Controls::from_array(self.mean[profile.index()])
    }

    /// The controls of a request for `profile`: the mean, or with `seed` a draw from the pure
    /// sequences' distribution, with `timing` and `asymmetry` replaced where given.
    pub fn resolve(
        &self,
        profile: Profile,
        timing: Option<Timing>,
        asymmetry: Option<f32>,
        seed: Option<u64>,
    ) -> Controls {
        let base = match seed {
            Some(s) => Controls::draw(profile, &self.draw, s),
            None => self.mean_controls(profile),
        };
        Controls {
            timing: timing.unwrap_or(base.timing),
            asymmetry: asymmetry.unwrap_or(base.asymmetry),
            intensity: base.intensity,
        }
    }

    /// The conditioning input of `controls` under `profile`: `(c - mean) / scale`, so the mean
    /// controls give zeros.
    pub fn normalise(&self, profile: Profile, controls: &Controls) -> [f32; N_CONTROLS] {
        let m = self.mean[profile.index()];
        let v = controls.to_array();
        std::array::from_fn(|j| (v[j] - m[j]) / self.scale[j])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::recipe::{LabelRecipe, ShapeWeight};

    fn recipe() -> LabelRecipe {
        LabelRecipe {
            name: "t".into(),
            why: "t".into(),
            weights: vec![ShapeWeight {
                shape: 0,
                name: "jawOpen".into(),
                weight: 0.5,
                lag: 0.0,
            }],
        }
    }

    #[test]
    fn controls_of_motion_sum_to_one_and_place_the_apex() {
        let cfg = MotionConfig::default();
        for seed in 0..50 {
            for profile in Profile::ALL {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let m = MotionParams::sample(&recipe(), profile, &cfg, &mut rng);
                let c = Controls::of_motion(&m);
                c.timing.validate(profile).unwrap();
                assert!(
                    (c.timing.apex_centre() - m.apex_time()).abs() < 1e-5
                        || profile == Profile::Hold
                );
                assert_eq!((c.asymmetry, c.intensity), (m.asymmetry, m.intensity));
            }
        }
    }

    #[test]
    fn draws_are_seeded() {
        let cfg = MotionConfig::default();
        let a = Controls::draw(Profile::Return, &cfg, 7);
        assert_eq!(a, Controls::draw(Profile::Return, &cfg, 7));
        assert_ne!(a, Controls::draw(Profile::Return, &cfg, 8));
        a.timing.validate(Profile::Return).unwrap();
        Controls::draw(Profile::Hold, &cfg, 7)
            .timing
            .validate(Profile::Hold)
            .unwrap();
    }

    #[test]
    fn timing_rejections_name_the_problem() {
        let t = |onset, apex, offset| Timing {
            onset,
            apex,
            offset,
        };
        assert!(
            t(0.3, 0.3, 0.3)
                .validate(Profile::Return)
                .unwrap_err()
                .contains("sum to 1")
        );
        assert!(
            t(0.5, 0.6, -0.1)
                .validate(Profile::Return)
                .unwrap_err()
                .contains("non-negative")
        );
        assert!(
            t(0.5, 0.3, 0.2)
                .validate(Profile::Hold)
                .unwrap_err()
                .contains("offset must be 0")
        );
        assert!(
            t(0.6, 0.4, 0.0)
                .validate(Profile::Return)
                .unwrap_err()
                .contains("positive offset")
        );
        t(0.6, 0.4, 0.0).validate(Profile::Hold).unwrap();
    }

    #[test]
    fn stats_normalise_the_mean_to_zero() {
        let samples: Vec<(Profile, Controls)> = (0..40)
            .flat_map(|s| Profile::ALL.map(|p| (p, Controls::draw(p, &MotionConfig::default(), s))))
            .collect();
        let stats = ControlStats::from_samples(&samples, MotionConfig::default()).unwrap();
        for p in Profile::ALL {
            let z = stats.normalise(p, &stats.mean_controls(p));
            assert!(z.iter().all(|v| v.abs() < 1e-6), "{z:?}");
            let hi = stats.max[p.index()];
            assert!(hi[4] <= 1.0 && stats.min[p.index()][4] >= 0.7);
        }
        assert_eq!(stats.mean[1][2], 0.0, "hold has no offset");
        assert!(ControlStats::from_samples(&samples[..1], MotionConfig::default()).is_none());
    }
}
