//! Continuous-time expression motion: per-sequence parameters (intensity,
//! onset/hold/offset timing, per-shape lags, left/right asymmetry) and the
//! blendshape weights they give at any normalised time `t` in [0, 1].
//!
//! Every shape follows an eased envelope: it rises over the onset interval
//! shifted by its lag, stays at 1, and (profile `return`) falls over the offset
//! interval shifted by the same lag. The timing is drawn so that every envelope
//! is exactly 0 at `t = 0` and exactly 1 at [`MotionParams::apex_time`]; the
//! weight of a shape is `recipe weight * intensity * side gain * envelope`.

use super::Profile;
use super::recipe::{CORRECTIVES, LabelRecipe, MAX_LAG};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Ranges the motion parameters are drawn from (recorded in the manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionConfig {
    /// Apex intensity multiplying the recipe.
    pub intensity: [f32; 2],
    /// Largest left/right weakening of one side.
    pub asymmetry: f32,
    /// Random jitter added to each shape's recipe lag (uniform in +-this).
    pub lag_jitter: f32,
    /// Profile `return`: relative phase lengths [rest before, onset, hold, offset, rest after].
    pub return_phases: [[f32; 2]; 5],
    /// Profile `hold`: relative phase lengths [rest before, onset, hold].
    pub hold_phases: [[f32; 2]; 3],
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            intensity: [0.7, 1.0],
            asymmetry: 0.15,
            lag_jitter: 0.06,
            // with |lag| <= 0.2: rest >= 0.2 onset keeps t = 0 neutral; hold >= 0.4 max(onset,
            // offset) keeps the apex at full weight for every shape.
            return_phases: [
                [0.08, 0.15],
                [0.2, 0.3],
                [0.15, 0.3],
                [0.2, 0.3],
                [0.08, 0.15],
            ],
            hold_phases: [[0.12, 0.2], [0.3, 0.5], [0.3, 0.5]],
        }
    }
}

impl MotionConfig {
    /// The wider ranges of ICT-4D's varied training sequences (`data synth --variations`):
    /// stronger asymmetry, a wider intensity and timings from early to late apexes, so that the
    /// landmark generators learn what each control does beyond the pure sequences' spread.
    pub fn varied() -> Self {
        Self {
            intensity: [0.5, 1.1],
            asymmetry: 0.8,
            lag_jitter: 0.06,
            return_phases: [
                [0.04, 0.5],
                [0.12, 0.5],
                [0.05, 0.5],
                [0.12, 0.5],
                [0.04, 0.5],
            ],
            hold_phases: [[0.04, 0.5], [0.15, 0.7], [0.1, 0.7]],
        }
    }
}

/// One shape's track in a sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShapeTrack {
    /// The shape's ARKit name (resolved to an index when a dataset is opened).
    pub name: String,
    /// The recipe's apex weight.
    pub weight: f32,
    /// Left/right asymmetry gain (1 for side-less shapes and the stronger side).
    pub side_gain: f32,
    /// Lag in units of the onset (offset) duration, |shift| <= 0.2.
    pub shift: f32,
}

impl ShapeTrack {
    /// The weight this shape reaches at apex.
    pub fn apex_weight(&self, intensity: f32) -> f32 {
        self.weight * intensity * self.side_gain
    }
}

/// One sequence's motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionParams {
    pub profile: Profile,
    pub intensity: f32,
    /// Signed asymmetry: > 0 weakens the `_L` side by this fraction, < 0 the `_R` side.
    pub asymmetry: f32,
    /// Onset interval [start, end] before per-shape shifts.
    pub onset: [f32; 2],
    /// Offset interval [start, end] (profile `return` only).
    pub offset: Option<[f32; 2]>,
    pub tracks: Vec<ShapeTrack>,
}

/// Motion-parameter problems found when a stored sequence is checked.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("motion parameters: {0}")]
pub struct MotionError(pub String);

impl MotionParams {
    /// Draw a sequence's motion for `recipe` and `profile`.
    pub fn sample<R: Rng + ?Sized>(
        recipe: &LabelRecipe,
        profile: Profile,
        config: &MotionConfig,
        rng: &mut R,
    ) -> Self {
        let (intensity, asymmetry, onset, offset) = draw_controls(profile, config, rng);
        let mut tracks: Vec<ShapeTrack> = recipe
            .weights
            .iter()
            .map(|w| {
                let jitter = uniform(rng, [-config.lag_jitter, config.lag_jitter]);
                ShapeTrack {
                    name: w.name.clone(),
                    weight: w.weight,
                    side_gain: side_gain(&w.name, asymmetry),
                    shift: (w.lag + jitter).clamp(-MAX_LAG, MAX_LAG),
                }
            })
            .collect();
        tie_correctives(&mut tracks);
        Self {
            profile,
            intensity,
            asymmetry,
            onset,
            offset,
            tracks,
        }
    }

    /// The time at which every shape is at full weight: the middle of the hold
    /// for `return`, the end for `hold`.
    pub fn apex_time(&self) -> f32 {
        match self.offset {
            Some(off) => 0.5 * (self.onset[1] + off[0]),
            None => 1.0,
        }
    }

    /// The envelope (0..1) of a track at time `t`.
    pub fn envelope(&self, track: &ShapeTrack, t: f32) -> f32 {
        let t = t.clamp(0.0, 1.0);
        let rise = phase(self.onset, track.shift, t);
        match self.offset {
            Some(off) => rise * (1.0 - phase(off, track.shift, t)),
            None => rise,
        }
    }

    /// Each track's weight at time `t`, in track order. Corrective shapes never
    /// exceed their driver.
    pub fn track_weights(&self, t: f32) -> Vec<f32> {
        let mut w: Vec<f32> = self
            .tracks
            .iter()
            .map(|tr| tr.apex_weight(self.intensity) * self.envelope(tr, t))
            .collect();
        for &(corrective, driver) in CORRECTIVES {
            let c = self.tracks.iter().position(|t| t.name == corrective);
            let d = self.tracks.iter().position(|t| t.name == driver);
            if let (Some(c), Some(d)) = (c, d) {
                w[c] = w[c].min(w[d]);
            }
        }
        w
    }

    /// Check a stored motion for values the sampler never makes.
    pub fn validate(&self) -> Result<(), MotionError> {
        let bad = |m: String| Err(MotionError(m));
        let finite = [self.intensity, self.asymmetry, self.onset[0], self.onset[1]]
            .iter()
            .chain(self.offset.iter().flatten())
            .all(|x| x.is_finite());
        if !finite {
            return bad("non-finite value".into());
        }
        if !(self.onset[0] > 0.0 && self.onset[1] > self.onset[0] && self.onset[1] <= 1.0) {
            return bad(format!(
                "onset {:?} is not an interval inside (0, 1]",
                self.onset
            ));
        }
        if let Some(off) = self.offset
            && !(off[0] >= self.onset[1] && off[1] > off[0] && off[1] <= 1.0)
        {
            return bad(format!(
                "offset {off:?} does not follow onset {:?}",
                self.onset
            ));
        }
        for tr in &self.tracks {
            let ok = tr.weight.is_finite()
                && tr.side_gain.is_finite()
                && tr.shift.is_finite()
                && tr.shift.abs() <= MAX_LAG + 1e-6;
            if !ok {
                return bad(format!(
                    "track `{}` has an invalid weight, gain or shift",
                    tr.name
                ));
            }
        }
        Ok(())
    }
}

/// The per-sequence draws of [`MotionParams::sample`], in its order: intensity, asymmetry,
/// onset interval, offset interval.
pub(crate) fn draw_controls<R: Rng + ?Sized>(
    profile: Profile,
    config: &MotionConfig,
    rng: &mut R,
) -> (f32, f32, [f32; 2], Option<[f32; 2]>) {
    let intensity = uniform(rng, config.intensity);
    let asymmetry = uniform(rng, [-config.asymmetry, config.asymmetry]);
    let (onset, offset) = sample_timing(profile, config, rng);
    (intensity, asymmetry, onset, offset)
}

/// Corrective shapes take their driver's shift (timing).
fn tie_correctives(tracks: &mut [ShapeTrack]) {
    for &(corrective, driver) in CORRECTIVES {
        let shift = tracks.iter().find(|t| t.name == driver).map(|t| t.shift);
        if let (Some(shift), Some(c)) = (shift, tracks.iter_mut().find(|t| t.name == corrective)) {
            c.shift = shift;
        }
    }
}

/// `_L` shapes lose `asymmetry` (if > 0), `_R` shapes lose `-asymmetry` (if < 0).
pub fn side_gain(name: &str, asymmetry: f32) -> f32 {
    if name.ends_with("_L") {
        1.0 - asymmetry.max(0.0)
    } else if name.ends_with("_R") {
        1.0 - (-asymmetry).max(0.0)
    } else {
        1.0
    }
}

/// Eased progress (0..1) through `interval` shifted by `shift` of its length.
fn phase(interval: [f32; 2], shift: f32, t: f32) -> f32 {
    let len = interval[1] - interval[0];
    let start = interval[0] + shift * len;
    let x = ((t - start) / len).clamp(0.0, 1.0);
    smoothstep(x)
}

/// `3x^2 - 2x^3`: 0 and 1 exactly at the ends, zero slope there.
pub fn smoothstep(x: f32) -> f32 {
    x * x * (3.0 - 2.0 * x)
}

/// Widens the rests and the hold of `return` phase lengths [rest, onset, hold, offset, rest]
/// so that every lagged envelope is 0 at both ends and 1 at the apex (a no-op for the default
/// ranges, which satisfy it by construction).
fn keep_envelopes_whole(p: &mut [f32; 5]) {
    p[0] = p[0].max(MAX_LAG * p[1]);
    p[4] = p[4].max(MAX_LAG * p[3]);
    p[2] = p[2].max(2.0 * MAX_LAG * p[1].max(p[3]));
}

fn uniform<R: Rng + ?Sized>(rng: &mut R, range: [f32; 2]) -> f32 {
    let u: f32 = rng.random();
    range[0] + (range[1] - range[0]) * u
}

/// (onset, offset) intervals: phase lengths drawn from the config, normalised to sum 1.
fn sample_timing<R: Rng + ?Sized>(
    profile: Profile,
    config: &MotionConfig,
    rng: &mut R,
) -> ([f32; 2], Option<[f32; 2]>) {
    match profile {
        Profile::Return => {
            let mut p = config.return_phases.map(|r| uniform(rng, r));
            keep_envelopes_whole(&mut p);
            let total: f32 = p.iter().sum();
            let p = p.map(|x| x / total);
            let on0 = p[0];
            let on1 = on0 + p[1];
            let off0 = on1 + p[2];
            let off1 = off0 + p[3];
            ([on0, on1], Some([off0, off1]))
        }
        Profile::Hold => {
            let mut p = config.hold_phases.map(|r| uniform(rng, r));
            // rest >= MAX_LAG onset keeps t = 0 neutral; hold >= MAX_LAG onset keeps t = 1 at apex
            p[0] = p[0].max(MAX_LAG * p[1]);
            p[2] = p[2].max(MAX_LAG * p[1]);
            let total: f32 = p.iter().sum();
            let p = p.map(|x| x / total);
            ([p[0], p[0] + p[1]], None)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::recipe::ShapeWeight;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn recipe() -> LabelRecipe {
        let w = |shape, name: &str, weight, lag| ShapeWeight {
            shape,
            name: name.to_string(),
            weight,
            lag,
        };
        LabelRecipe {
            name: "test".into(),
            why: "t".into(),
            weights: vec![
                w(0, "mouthSmile_L", 0.9, 0.2),
                w(1, "mouthSmile_R", 0.9, 0.2),
                w(2, "jawOpen", 0.5, -0.2),
                w(3, "mouthClose", 0.4, 0.0),
                w(4, "browInnerUp_L", 0.3, -0.1),
            ],
        }
    }

    #[test]
    fn neutral_at_zero_and_full_at_apex() {
        let cfg = MotionConfig::default();
        let r = recipe();
        for seed in 0..300 {
            for profile in Profile::ALL {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let m = MotionParams::sample(&r, profile, &cfg, &mut rng);
                m.validate().unwrap();
                assert!(
                    m.track_weights(0.0).iter().all(|&w| w == 0.0),
                    "seed {seed} {profile}"
                );
                let apex = m.track_weights(m.apex_time());
                for (w, tr) in apex.iter().zip(&m.tracks) {
                    assert_eq!(
                        *w,
                        tr.weight * m.intensity * tr.side_gain,
                        "seed {seed} {profile} {}",
                        tr.name
                    );
                }
                if profile == Profile::Return {
                    assert!(
                        m.track_weights(1.0).iter().all(|&w| w == 0.0),
                        "return ends neutral"
                    );
                } else {
                    assert_eq!(m.track_weights(1.0), apex, "hold ends at apex");
                }
                assert!((0.7..=1.0).contains(&m.intensity));
            }
        }
    }

    #[test]
    fn asymmetry_weakens_one_side_only() {
        assert_eq!(side_gain("mouthSmile_L", 0.1), 0.9);
        assert_eq!(side_gain("mouthSmile_R", 0.1), 1.0);
        assert_eq!(side_gain("mouthSmile_R", -0.1), 0.9);
        assert_eq!(side_gain("jawOpen", -0.1), 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let m = MotionParams::sample(
            &recipe(),
            Profile::Return,
            &MotionConfig::default(),
            &mut rng,
        );
        assert!(m.asymmetry != 0.0);
        let (l, r) = (&m.tracks[0], &m.tracks[1]);
        assert!(l.side_gain != r.side_gain && l.side_gain.max(r.side_gain) == 1.0);
    }

    #[test]
    fn corrective_follows_driver_and_never_exceeds_it() {
        for seed in 0..50 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let m = MotionParams::sample(
                &recipe(),
                Profile::Return,
                &MotionConfig::default(),
                &mut rng,
            );
            assert_eq!(m.tracks[3].shift, m.tracks[2].shift);
            for i in 0..=100 {
                let w = m.track_weights(i as f32 / 100.0);
                assert!(w[3] <= w[2], "mouthClose {} above jawOpen {}", w[3], w[2]);
            }
        }
    }

    #[test]
    fn lags_shift_the_onset() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let cfg = MotionConfig {
            lag_jitter: 0.0,
            ..MotionConfig::default()
        };
        let m = MotionParams::sample(&recipe(), Profile::Hold, &cfg, &mut rng);
        let mid = 0.5 * (m.onset[0] + m.onset[1]);
        // the lagging smile is behind the leading jaw in mid-onset
        let smile = m.envelope(&m.tracks[0], mid);
        let jaw = m.envelope(&m.tracks[2], mid);
        assert!(smile < jaw - 0.2, "smile {smile} jaw {jaw}");
    }

    #[test]
    fn envelope_is_smooth_and_bounded() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let m = MotionParams::sample(
            &recipe(),
            Profile::Return,
            &MotionConfig::default(),
            &mut rng,
        );
        let tr = &m.tracks[2];
        let mut prev = m.envelope(tr, 0.0);
        for i in 1..=1000 {
            let e = m.envelope(tr, i as f32 / 1000.0);
            assert!((0.0..=1.0).contains(&e));
            assert!((e - prev).abs() < 0.02, "jump at {i}");
            prev = e;
        }
    }
}
