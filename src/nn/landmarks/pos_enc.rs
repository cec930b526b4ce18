//! Framerate-aware relative positional encoding and the frequency embedding `freq_t` of FC-LSTM.
//!
//! Frame `i` of an `n`-frame sequence at `fps` frames per second is at time `p_i = i / fps`; the
//! sequence lasts `L = (n - 1) / fps`, so the relative position is `p~_i = p_i / L = i / (n - 1)`
//! (the frame rate cancels: what reaches the network is the *step* `1 / (n - 1)` between
//! neighbouring positions, i.e. the sampling frequency relative to the duration).
//!
//! `PE(p)^{2j} = sin(s p~ / 10000^{2j/d})`, `PE(p)^{2j+1} = cos(s p~ / 10000^{2j/d})` with `s` the
//! configurable [`PositionalEncoding::scale`] (`s = 1` is the paper's formula; the model's
//! default is 2π, see [`super::fc_lstm::DEFAULT_PE_SCALE`] for why).
//!
//! `freq_t = Emb(PE(p_{t-1}), PE(p_t), PE(p_{t+1}))`, `Emb` a Linear over the concatenation; at the
//! last frame `p_{t+1}` is extrapolated by one frame step (`p_{n-1} + 1/fps`, i.e. `p~ = n/(n-1)`).

use candle_core::{Device, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::LandmarkError;
use crate::data::controls::Timing;
use crate::nn::ops::linear;

/// Checks `n >= 2` and a finite, positive frame rate.
pub fn check_length(n: usize, fps: f32) -> Result<(), LandmarkError> {
    if n < 2 {
        return Err(LandmarkError::Invalid(format!(
            "a sequence needs at least 2 frames, got {n}"
        )));
    }
    if !fps.is_finite() || fps <= 0.0 {
        return Err(LandmarkError::Invalid(format!(
            "fps must be finite and positive, got {fps}"
        )));
    }
    Ok(())
}

/// `p~ = p / L` for frame `frame` (which may be `n`, the extrapolated frame after the last) of an
/// `n`-frame sequence at `fps`: `p = frame / fps`, `L = (n - 1) / fps`.
pub fn relative_position(frame: usize, n: usize, fps: f32) -> Result<f32, LandmarkError> {
    check_length(n, fps)?;
    let p = frame as f64 / fps as f64;
    let duration = (n - 1) as f64 / fps as f64;
    Ok((p / duration) as f32)
}

/// The sinusoidal encoding of a relative position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionalEncoding {
    /// Encoding width `d` (even).
    pub dim: usize,
    /// Multiplier `s` applied to `p~` before the sinusoids (`1` = the paper's formula).
    pub scale: f32,
}

impl PositionalEncoding {
    /// An encoding of width `dim` (must be even and non-zero) and position scale `scale`.
    pub fn new(dim: usize, scale: f32) -> Result<Self, LandmarkError> {
        if dim == 0 || !dim.is_multiple_of(2) {
            return Err(LandmarkError::Invalid(format!(
                "positional encoding width must be even and non-zero, got {dim}"
            )));
        }
        if !scale.is_finite() || scale <= 0.0 {
            return Err(LandmarkError::Invalid(format!(
                "positional encoding scale must be finite and positive, got {scale}"
            )));
        }
        Ok(Self { dim, scale })
    }

    /// `PE(p~)`: `dim` values, sin at even and cos at odd indices.
    pub fn encode(&self, p_rel: f32) -> Vec<f32> {
        let mut out = vec![0f32; self.dim];
        self.encode_into(p_rel, &mut out);
        out
    }

    fn encode_into(&self, p_rel: f32, out: &mut [f32]) {
        let d = self.dim as f64;
        let p = self.scale as f64 * p_rel as f64;
        for j in 0..self.dim / 2 {
            let angle = p / 10000f64.powf(2.0 * j as f64 / d);
            out[2 * j] = angle.sin() as f32;
            out[2 * j + 1] = angle.cos() as f32;
        }
    }

    /// The step table: row `t - 1` (for t = 1..n-1) is `[PE(p~_{t-1}), PE(p~_t), PE(p~_{t+1})]`,
    /// a `[n - 1, 3 * dim]` tensor.
    pub fn step_table(&self, n: usize, fps: f32, device: &Device) -> Result<Tensor, LandmarkError> {
        let data = self.step_rows(n, fps, None)?;
        Ok(Tensor::from_vec(data, (n - 1, 3 * self.dim), device)?)
    }

    /// Per sequence, [`Self::step_table`] with its relative positions through its time warp:
    /// `[B, n - 1, 3 * dim]`.
    pub fn step_table_warped(
        &self,
        n: usize,
        fps: f32,
        warps: &[Option<TimeWarp>],
        device: &Device,
    ) -> Result<Tensor, LandmarkError> {
        per_sequence(warps, n, 3 * self.dim, device, |w| {
            self.step_rows(n, fps, w)
        })
    }

    fn step_rows(
        &self,
        n: usize,
        fps: f32,
        warp: Option<&TimeWarp>,
    ) -> Result<Vec<f32>, LandmarkError> {
        let width = 3 * self.dim;
        let positions = step_positions(n, fps, warp)?;
        let mut data = vec![0f32; (n - 1) * width];
        for (row, triple) in data.chunks_exact_mut(width).zip(&positions) {
            for (k, &p) in triple.iter().enumerate() {
                self.encode_into(p, &mut row[k * self.dim..(k + 1) * self.dim]);
            }
        }
        Ok(data)
    }

    /// Per-frame table for frames 1..n-1: row `t - 1` is `[p~_t, PE(p~_t)]`, `[n - 1, 1 + dim]`
    /// (the `mlp` baseline's position input).
    pub fn frame_table(
        &self,
        n: usize,
        fps: f32,
        device: &Device,
    ) -> Result<Tensor, LandmarkError> {
        let data = self.frame_rows(n, fps, None)?;
        Ok(Tensor::from_vec(data, (n - 1, 1 + self.dim), device)?)
    }

    /// Per sequence, [`Self::frame_table`] through its time warp: `[B, n - 1, 1 + dim]`.
    pub fn frame_table_warped(
        &self,
        n: usize,
        fps: f32,
        warps: &[Option<TimeWarp>],
        device: &Device,
    ) -> Result<Tensor, LandmarkError> {
        per_sequence(warps, n, 1 + self.dim, device, |w| {
            self.frame_rows(n, fps, w)
        })
    }

    fn frame_rows(
        &self,
        n: usize,
        fps: f32,
        warp: Option<&TimeWarp>,
    ) -> Result<Vec<f32>, LandmarkError> {
        check_length(n, fps)?;
        let width = 1 + self.dim;
        let mut data = vec![0f32; (n - 1) * width];
        for t in 1..n {
            let row = &mut data[(t - 1) * width..t * width];
            let p = warp_position(relative_position(t, n, fps)?, warp);
            row[0] = p;
            self.encode_into(p, &mut row[1..]);
        }
        Ok(data)
    }
}

/// `Emb`: the Linear that maps the three neighbouring encodings to `freq_t`.
/// Tensor names under its prefix: `weight` `[out_dim, 3 * pe_dim]`, `bias` `[out_dim]`.
/// A sequence's timing control as a warp of relative time (DESIGN section 10): the piecewise-
/// linear map that takes the requested phase boundaries (end of the rise, end of the apex) to
/// the training mean's, so that a generator reading warped time sees every sequence at the
/// mean timing, and a requested timing moves the motion by construction. Beyond 1 (the step
/// tables' look-ahead) the last phase's slope continues.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeWarp {
    /// Requested knots: end of the rise, end of the apex (1 for `hold`).
    from: [f32; 2],
    /// The mean's knots.
    to: [f32; 2],
}

impl TimeWarp {
    /// The warp from requested knots to mean knots; `None` when they are not increasing
    /// inside (0, 1] or already equal.
    pub fn new(from: [f32; 2], to: [f32; 2]) -> Option<Self> {
        let ok = |k: [f32; 2]| k[0] > 0.0 && k[1] > k[0] && k[1] <= 1.0 + 1e-6;
        (ok(from) && ok(to) && from != to).then_some(Self { from, to })
    }

    /// The warp taking timing `from`'s phase boundaries (end of the rise, end of the apex) to
    /// `to`'s; `None` when they are equal or not increasing.
    pub fn between(from: &Timing, to: &Timing) -> Option<Self> {
        let knots = |t: &Timing| [t.onset, t.onset + t.apex];
        Self::new(knots(from), knots(to))
    }

    /// Warped relative time of `p`.
    pub fn apply(&self, p: f32) -> f32 {
        let xs = [0.0, self.from[0], self.from[1], 1.0];
        let ys = [0.0, self.to[0], self.to[1], 1.0];
        let last = if xs[3] - xs[2] > 1e-6 { 2 } else { 1 };
        let seg = (0..=last).find(|&i| p <= xs[i + 1]).unwrap_or(last);
        let slope = (ys[seg + 1] - ys[seg]) / (xs[seg + 1] - xs[seg]);
        ys[seg] + (p - xs[seg]) * slope
    }
}

fn warp_position(p: f32, warp: Option<&TimeWarp>) -> f32 {
    warp.map_or(p, |w| w.apply(p))
}

/// Per step t = 1..n-1, the (warped) relative positions of frames t-1, t and t+1: what the
/// step table encodes, and the FC-LSTM step graph's `progress` input.
pub fn step_positions(
    n: usize,
    fps: f32,
    warp: Option<&TimeWarp>,
) -> Result<Vec<[f32; 3]>, LandmarkError> {
    check_length(n, fps)?;
    let at = |k: usize| -> Result<f32, LandmarkError> {
        Ok(warp_position(relative_position(k, n, fps)?, warp))
    };
    (1..n)
        .map(|t| Ok([at(t - 1)?, at(t)?, at(t + 1)?]))
        .collect()
}

/// One `[n - 1, width]` table per sequence from `rows` (of its warp), stacked: `[B, n - 1, width]`.
fn per_sequence(
    warps: &[Option<TimeWarp>],
    n: usize,
    width: usize,
    device: &Device,
    rows: impl Fn(Option<&TimeWarp>) -> Result<Vec<f32>, LandmarkError>,
) -> Result<Tensor, LandmarkError> {
    let mut data = Vec::with_capacity(warps.len() * n.saturating_sub(1) * width);
    for w in warps {
        data.extend(rows(w.as_ref())?);
    }
    Ok(Tensor::from_vec(
        data,
        (warps.len(), n.saturating_sub(1), width),
        device,
    )?)
}

#[derive(Debug, Clone)]
pub struct FreqEmbedding {
    encoding: PositionalEncoding,
    linear: Linear,
}

impl FreqEmbedding {
    /// A frequency embedding producing `out_dim` features from `encoding`.
    pub fn new(
        encoding: PositionalEncoding,
        out_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self, LandmarkError> {
        let linear = candle_nn::linear(3 * encoding.dim, out_dim, vb)?;
        Ok(Self { encoding, linear })
    }

    /// The encoding it uses.
    pub fn encoding(&self) -> PositionalEncoding {
        self.encoding
    }

    /// `freq_t` for every step t = 1..n-1: `[n - 1, out_dim]`.
    pub fn steps(&self, n: usize, fps: f32, device: &Device) -> Result<Tensor, LandmarkError> {
        let table = self.encoding.step_table(n, fps, device)?;
        Ok(linear(&self.linear, &table)?)
    }

    /// `[n - 1, F]` when no sequence has a warp (shared by the batch), else `[B, n - 1, F]`.
    pub fn steps_warped(
        &self,
        n: usize,
        fps: f32,
        warps: &[Option<TimeWarp>],
        device: &Device,
    ) -> Result<Tensor, LandmarkError> {
        if warps.iter().all(Option::is_none) {
            return self.steps(n, fps, device);
        }
        let table = self.encoding.step_table_warped(n, fps, warps, device)?;
        Ok(linear(&self.linear, &table)?)
    }

    /// `freq` from an explicit `[*, 3 * pe_dim]` concatenation of encodings.
    pub fn forward(&self, triple: &Tensor) -> Result<Tensor, LandmarkError> {
        Ok(linear(&self.linear, triple)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_warp_maps_the_knots_and_is_monotone() {
        let w = TimeWarp::new([0.2, 0.3], [0.4, 0.6]).unwrap();
        for (p, want) in [
            (0.0, 0.0),
            (0.1, 0.2),
            (0.2, 0.4),
            (0.25, 0.5),
            (0.3, 0.6),
            (1.0, 1.0),
        ] {
            assert!((w.apply(p) - want).abs() < 1e-6, "{p}: {}", w.apply(p));
        }
        // beyond 1 the last phase's slope (0.4 / 0.7) continues
        assert!((w.apply(1.1) - (1.0 + 0.1 * 0.4 / 0.7)).abs() < 1e-6);
        let hold = TimeWarp::new([0.5, 1.0], [0.6, 1.0]).unwrap();
        assert!((hold.apply(0.25) - 0.3).abs() < 1e-6);
        assert!((hold.apply(1.1) - (1.0 + 0.1 * 0.4 / 0.5)).abs() < 1e-6);
        assert!(TimeWarp::new([0.5, 0.4], [0.4, 0.6]).is_none());
        assert!(
            TimeWarp::new([0.4, 0.6], [0.4, 0.6]).is_none(),
            "identity is no warp"
        );
        let mut prev = -1.0;
        for i in 0..=120 {
            let y = w.apply(i as f32 / 100.0);
            assert!(y > prev);
            prev = y;
        }
    }

    #[test]
    fn warped_tables_equal_the_plain_ones_without_a_warp() {
        let pe = PositionalEncoding::new(4, 1.0).unwrap();
        let plain = pe.frame_table(7, 30.0, &Device::Cpu).unwrap();
        let warped = pe
            .frame_table_warped(
                7,
                30.0,
                &[None, TimeWarp::new([0.2, 0.3], [0.4, 0.6])],
                &Device::Cpu,
            )
            .unwrap();
        assert_eq!(warped.dims(), &[2, 6, 5]);
        let row0 = warped
            .get(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(row0, plain.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let row1 = warped.get(1).unwrap().to_vec2::<f32>().unwrap();
        // frame 1 of 7 is at p = 1/6, warped by the first phase's slope 2
        assert!((row1[0][0] - 2.0 / 6.0).abs() < 1e-6);
    }

    #[test]
    fn relative_position_is_time_over_duration() {
        // 31 frames at 30 fps: 1 s long; frame 15 is at 0.5 s.
        assert!((relative_position(15, 31, 30.0).unwrap() - 0.5).abs() < 1e-7);
        assert_eq!(relative_position(0, 31, 30.0).unwrap(), 0.0);
        assert!((relative_position(30, 31, 30.0).unwrap() - 1.0).abs() < 1e-7);
        // The extrapolated frame after the last of 5 frames: p~ = 5/4.
        assert!((relative_position(5, 5, 60.0).unwrap() - 1.25).abs() < 1e-7);
        assert!(relative_position(0, 1, 30.0).is_err());
        assert!(relative_position(0, 3, 0.0).is_err());
        assert!(relative_position(0, 3, f32::NAN).is_err());
    }

    #[test]
    fn encoding_values_at_known_points() {
        let pe = PositionalEncoding::new(4, 1.0).unwrap();
        // p~ = 0: sin 0 = 0, cos 0 = 1 in every pair.
        assert_eq!(pe.encode(0.0), vec![0.0, 1.0, 0.0, 1.0]);
        // p~ = 1, d = 4: j = 0 -> angle 1; j = 1 -> angle 1 / 10000^(2/4) = 0.01.
        let v = pe.encode(1.0);
        let expected = [1f32.sin(), 1f32.cos(), 0.01f32.sin(), 0.01f32.cos()];
        for (a, b) in v.iter().zip(expected) {
            assert!((a - b).abs() < 1e-6, "{v:?} vs {expected:?}");
        }
        // The scale multiplies p~: scale 2 at p~ = 0.5 equals scale 1 at p~ = 1.
        let scaled = PositionalEncoding::new(4, 2.0).unwrap().encode(0.5);
        for (a, b) in scaled.iter().zip(v) {
            assert!((a - b).abs() < 1e-6);
        }
        assert!(PositionalEncoding::new(3, 1.0).is_err());
        assert!(PositionalEncoding::new(0, 1.0).is_err());
        assert!(PositionalEncoding::new(4, 0.0).is_err());
    }

    #[test]
    fn default_scale_turns_the_fastest_pair_once_per_sequence() {
        let pe =
            PositionalEncoding::new(16, crate::nn::landmarks::fc_lstm::DEFAULT_PE_SCALE).unwrap();
        let (start, mid, end) = (pe.encode(0.0), pe.encode(0.5), pe.encode(1.0));
        assert!((start[0] - end[0]).abs() < 1e-5 && (start[1] - end[1]).abs() < 1e-5);
        assert!(
            (mid[1] + 1.0).abs() < 1e-5,
            "half a turn at p~ = 0.5: cos = -1"
        );
        // The paper's s = 1: pair 1 turns by only 10000^(-2/16) = 0.32 rad over the sequence.
        let paper = PositionalEncoding::new(16, 1.0).unwrap();
        let turn = paper.encode(1.0)[2].asin();
        assert!((turn - 10000f32.powf(-2.0 / 16.0)).abs() < 1e-5);
    }

    #[test]
    fn step_table_rows_hold_previous_current_next() {
        let pe = PositionalEncoding::new(2, 1.0).unwrap();
        let table = pe.step_table(3, 30.0, &Device::Cpu).unwrap();
        assert_eq!(table.dims(), &[2, 6]);
        let rows = table.to_vec2::<f32>().unwrap();
        // n = 3: p~ = 0, 0.5, 1 and the extrapolated 1.5.
        let enc = |p: f32| [p.sin(), p.cos()];
        let expect = [
            [enc(0.0), enc(0.5), enc(1.0)].concat(),
            [enc(0.5), enc(1.0), enc(1.5)].concat(),
        ];
        for (row, exp) in rows.iter().zip(expect.iter()) {
            for (a, b) in row.iter().zip(exp) {
                assert!((a - b).abs() < 1e-6, "{row:?} vs {exp:?}");
            }
        }
    }

    #[test]
    fn frame_table_starts_with_relative_position() {
        let pe = PositionalEncoding::new(2, 1.0).unwrap();
        let rows = pe
            .frame_table(5, 24.0, &Device::Cpu)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(rows.len(), 4);
        for (k, row) in rows.iter().enumerate() {
            let p = (k + 1) as f32 / 4.0;
            assert!((row[0] - p).abs() < 1e-7);
            assert!((row[1] - p.sin()).abs() < 1e-6);
            assert!((row[2] - p.cos()).abs() < 1e-6);
        }
    }
}
