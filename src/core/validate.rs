//! The one set of request limits and the one validation of a generation request. The server's
//! request parsing, the `generate` command and every [`Generator`](super::Generator) call these
//! functions, so they refuse the same request with the same message and field.

use super::{ControlParams, GenerateError, GenerateParams, ModelInfo, OutputKind, Profile};
use crate::mesh::Mesh;

/// Fewest frames of a sequence (frame 0 is the neutral itself).
pub const MIN_FRAMES: usize = 2;
/// Slowest and fastest frame rates any request may ask for (the model's own range also applies).
pub const FPS_RANGE: (f32, f32) = (1.0, 240.0);
/// Frame rate of a request that names none (clamped into the accepted range).
pub const DEFAULT_FPS: f32 = 30.0;
/// Accepted `intensity` range.
pub const INTENSITY_RANGE: (f32, f32) = (0.0, 2.0);
/// Intensity of a request that names none.
pub const DEFAULT_INTENSITY: f32 = 1.0;
/// A neutral whose bounding-box diagonal differs from the template's by more than this factor
/// (either way) is refused as far outside the template's scale.
pub const SCALE_TOLERANCE: f32 = 2.0;
/// A neutral whose centroid is further from the template's than this fraction of the template's
/// bounding-box diagonal is refused as not aligned.
pub const MAX_CENTRE_OFFSET: f32 = 0.5;

/// A request as a face (HTTP body, query string, command line) gives it: unset fields take their
/// defaults in [`resolve`]. The neutral is already in the model's units.
#[derive(Debug, Clone, Default)]
pub struct RequestSpec {
    pub label: String,
    pub profile: Option<Profile>,
    pub frames: Option<usize>,
    /// Length in seconds instead of `frames`: `round(duration * fps) + 1` frames.
    pub duration: Option<f32>,
    pub fps: Option<f32>,
    pub neutral: Option<Vec<[f32; 3]>>,
    pub intensity: Option<f32>,
    pub output: Option<OutputKind>,
    pub include_landmarks: bool,
    pub controls: ControlParams,
}

/// Apply defaults, check every field against the model (and a face's own `max_frames`, which
/// can only lower the model's), and return the parameters to generate with.
pub fn resolve(
    spec: RequestSpec,
    info: &ModelInfo,
    template: &Mesh,
    max_frames: usize,
) -> Result<GenerateParams, GenerateError> {
    check_label(&spec.label, info)?;
    let (lo, hi) = fps_range(info);
    let fps = spec
        .fps
        .unwrap_or_else(|| DEFAULT_FPS.clamp(lo, hi.max(lo)));
    check_fps(fps, info)?;
    let frames = frame_count(
        spec.frames,
        spec.duration,
        fps,
        max_frames.min(info.max_frames),
    )?;
    let intensity = spec.intensity.unwrap_or(DEFAULT_INTENSITY);
    check_intensity(intensity)?;
    let profile = spec.profile.unwrap_or_default();
    check_controls(&spec.controls, profile, info)?;
    if let Some(neutral) = &spec.neutral {
        check_neutral(neutral, info, template)?;
    }
    Ok(GenerateParams {
        label: spec.label,
        profile,
        frames,
        fps,
        neutral: spec.neutral,
        intensity,
        output: spec.output.unwrap_or_default(),
        include_landmarks: spec.include_landmarks,
        controls: spec.controls,
    })
}

/// Check parameters built by hand (the default of [`Generator::validate`](super::Generator)):
/// the same checks, in the same order, as [`resolve`].
pub fn validate(
    params: &GenerateParams,
    info: &ModelInfo,
    template: &Mesh,
) -> Result<(), GenerateError> {
    check_label(&params.label, info)?;
    check_fps(params.fps, info)?;
    check_frames(params.frames, info.max_frames, "frames")?;
    check_intensity(params.intensity)?;
    check_controls(&params.controls, params.profile, info)?;
    if let Some(neutral) = &params.neutral {
        check_neutral(neutral, info, template)?;
    }
    Ok(())
}

/// Accepted `asymmetry` range.
pub const ASYMMETRY_RANGE: (f32, f32) = (-1.0, 1.0);
/// Tolerance on a label mix's weight sum.
pub const MIX_SUM_TOLERANCE: f32 = 1e-3;

/// The controls of DESIGN section 10: a mix of known labels with non-negative weights summing
/// to 1 (field `label`), timing fractions summing to 1 (`timing`), asymmetry in -1..1
/// (`asymmetry`); timing, asymmetry and seed only for a model that takes controls.
pub fn check_controls(
    c: &ControlParams,
    profile: Profile,
    info: &ModelInfo,
) -> Result<(), GenerateError> {
    if let Some(mix) = &c.mix {
        check_mix(mix, info)?;
    }
    if info.controls.is_none() && c.any_motion_control() {
        let field = if c.timing.is_some() {
            "timing"
        } else if c.asymmetry.is_some() {
            "asymmetry"
        } else {
            "seed"
        };
        return Err(GenerateError::validation(
            field,
            format!(
                "this model's landmark generator takes no controls, so `{field}` cannot be honoured"
            ),
        ));
    }
    if let Some(t) = &c.timing {
        t.validate(profile)
            .map_err(|m| GenerateError::validation("timing", m))?;
    }
    if let Some(a) = c.asymmetry
        && !(a.is_finite() && (ASYMMETRY_RANGE.0..=ASYMMETRY_RANGE.1).contains(&a))
    {
        return Err(GenerateError::validation(
            "asymmetry",
            format!(
                "asymmetry must be in [{}, {}], got {a}",
                ASYMMETRY_RANGE.0, ASYMMETRY_RANGE.1
            ),
        ));
    }
    Ok(())
}

/// A label mix: non-empty, known labels each named once, weights finite and non-negative,
/// summing to 1.
fn check_mix(mix: &[(String, f32)], info: &ModelInfo) -> Result<(), GenerateError> {
    if mix.is_empty() {
        return Err(GenerateError::validation(
            "label",
            "a label mix needs at least one label",
        ));
    }
    let mut seen = std::collections::HashSet::new();
    for (name, w) in mix {
        check_label(name, info)?;
        if !seen.insert(name.as_str()) {
            return Err(GenerateError::validation(
                "label",
                format!("label `{name}` appears twice in the mix"),
            ));
        }
        if !(w.is_finite() && *w >= 0.0) {
            return Err(GenerateError::validation(
                "label",
                format!("the weight of `{name}` must be a non-negative number, got {w}"),
            ));
        }
    }
    let sum: f32 = mix.iter().map(|(_, w)| w).sum();
    if (sum - 1.0).abs() > MIX_SUM_TOLERANCE {
        return Err(GenerateError::validation(
            "label",
            format!("the label mix's weights must sum to 1, got {sum}"),
        ));
    }
    Ok(())
}

/// Per label, its weight in the request: the mix's, or 1 for `label`.
pub fn label_weights(params: &GenerateParams, info: &ModelInfo) -> Result<Vec<f32>, GenerateError> {
    let mut w = vec![0.0; info.labels.len()];
    match &params.controls.mix {
        Some(mix) => {
            for (name, x) in mix {
                w[check_label(name, info)?] += x;
            }
        }
        None => w[check_label(&params.label, info)?] = 1.0,
    }
    Ok(w)
}

/// The label's index among the model's labels.
pub fn check_label(label: &str, info: &ModelInfo) -> Result<usize, GenerateError> {
    info.labels.iter().position(|l| l == label).ok_or_else(|| {
        GenerateError::validation(
            "label",
            format!(
                "unknown label `{label}`; known labels: {}",
                info.labels.join(", ")
            ),
        )
    })
}

/// The accepted frame rates: [`FPS_RANGE`] within the model's own range.
pub fn fps_range(info: &ModelInfo) -> (f32, f32) {
    (FPS_RANGE.0.max(info.fps_min), FPS_RANGE.1.min(info.fps_max))
}

pub fn check_fps(fps: f32, info: &ModelInfo) -> Result<(), GenerateError> {
    let (lo, hi) = fps_range(info);
    if fps.is_finite() && fps >= lo && fps <= hi {
        Ok(())
    } else {
        Err(GenerateError::validation(
            "fps",
            format!("fps must be within {lo}..={hi}, got {fps}"),
        ))
    }
}

/// The frame count of `frames` or `duration` (exactly one of them) at `fps`, within
/// `MIN_FRAMES..=max_frames`; a fault names the field the count came from.
pub fn frame_count(
    frames: Option<usize>,
    duration: Option<f32>,
    fps: f32,
    max_frames: usize,
) -> Result<usize, GenerateError> {
    let (frames, field) = match (frames, duration) {
        (Some(_), Some(_)) => {
            return Err(GenerateError::validation(
                "frames",
                "give `frames` or `duration`, not both",
            ));
        }
        (None, None) => {
            return Err(GenerateError::validation(
                "frames",
                "give `frames` or `duration`",
            ));
        }
        (Some(n), None) => (n, "frames"),
        (None, Some(seconds)) => {
            if !(seconds.is_finite() && seconds > 0.0) {
                return Err(GenerateError::validation(
                    "duration",
                    format!("duration must be a positive number of seconds, got {seconds}"),
                ));
            }
            let n = f64::from(seconds) * f64::from(fps);
            if n > max_frames as f64 {
                return Err(GenerateError::validation(
                    "duration",
                    format!("{seconds} s at {fps} fps is more than {max_frames} frames"),
                ));
            }
            (n.round() as usize + 1, "duration")
        }
    };
    check_frames(frames, max_frames, field)?;
    Ok(frames)
}

fn check_frames(frames: usize, max_frames: usize, field: &str) -> Result<(), GenerateError> {
    if (MIN_FRAMES..=max_frames).contains(&frames) {
        Ok(())
    } else {
        Err(GenerateError::validation(
            field,
            format!("frames must be within {MIN_FRAMES}..={max_frames}, got {frames}"),
        ))
    }
}

pub fn check_intensity(intensity: f32) -> Result<(), GenerateError> {
    let (lo, hi) = INTENSITY_RANGE;
    if intensity.is_finite() && (lo..=hi).contains(&intensity) {
        Ok(())
    } else {
        Err(GenerateError::validation(
            "intensity",
            format!("intensity must be within {lo}..={hi}, got {intensity}"),
        ))
    }
}

/// A neutral (model units) must have the template's vertex count, finite coordinates, a size
/// within [`SCALE_TOLERANCE`] of the template's and a centre near the template's.
pub fn check_neutral(
    neutral: &[[f32; 3]],
    info: &ModelInfo,
    template: &Mesh,
) -> Result<(), GenerateError> {
    let refuse = |message: String| GenerateError::validation("neutral", message);
    let v = info.vertex_count;
    if neutral.len() != v {
        return Err(refuse(format!(
            "the neutral has {} vertices; the model's template has {v}",
            neutral.len()
        )));
    }
    if let Some(i) = neutral
        .iter()
        .position(|p| p.iter().any(|x| !x.is_finite()))
    {
        return Err(refuse(format!(
            "vertex {i} has a NaN or infinite coordinate"
        )));
    }
    let template_diagonal = template.bbox_diagonal();
    if template_diagonal > 0.0 {
        let diagonal = Mesh::new(neutral.to_vec(), Vec::new()).bbox_diagonal();
        let ratio = diagonal / template_diagonal;
        let accepted = 1.0 / SCALE_TOLERANCE..=SCALE_TOLERANCE;
        if !(ratio.is_finite() && accepted.contains(&ratio)) {
            return Err(refuse(format!(
                "the neutral is {ratio:.2}x the template's size ({diagonal:.3} vs {template_diagonal:.3} {} across; accepted {:.2}x..={SCALE_TOLERANCE}x); check its units",
                info.units,
                1.0 / SCALE_TOLERANCE
            )));
        }
        let offset = distance(centroid(neutral), centroid(&template.vertices));
        if offset > MAX_CENTRE_OFFSET * template_diagonal {
            return Err(refuse(format!(
                "the neutral is centred {offset:.1} {} away from the template; align it first",
                info.units
            )));
        }
    }
    Ok(())
}

fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let n = points.len().max(1) as f64;
    let mut c = [0f64; 3];
    for p in points {
        for k in 0..3 {
            c[k] += f64::from(p[k]) / n;
        }
    }
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

fn distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mix_is_named_in_the_command_line_syntax() {
        let mut p = GenerateParams {
            label: "happy".into(),
            profile: Profile::Return,
            frames: 10,
            fps: 30.0,
            neutral: None,
            intensity: 1.0,
            output: OutputKind::Positions,
            include_landmarks: false,
            controls: ControlParams::default(),
        };
        assert_eq!(p.label_text(), "happy");
        p.controls.mix = Some(vec![("happy".into(), 0.6), ("surprise".into(), 0.4)]);
        assert_eq!(p.label_text(), "happy=0.6,surprise=0.4");
    }

    fn info() -> ModelInfo {
        ModelInfo {
            name: "t".into(),
            labels: vec!["smile".into()],
            profiles: vec!["return".into(), "hold".into()],
            units: "cm".into(),
            vertex_count: 4,
            landmark_count: 0,
            fps_min: 1.0,
            fps_max: 240.0,
            max_frames: 100,
            decode_precision: "f32".into(),
            controls: None,
        }
    }

    fn template() -> Mesh {
        Mesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
            ],
            Vec::new(),
        )
    }

    fn field(e: GenerateError) -> String {
        match e {
            GenerateError::Validation { field, .. } => field,
            other => panic!("not a validation error: {other}"),
        }
    }

    #[test]
    fn defaults_apply_and_every_limit_names_its_field() {
        let (info, t) = (info(), template());
        let spec = |f: &dyn Fn(&mut RequestSpec)| {
            let mut s = RequestSpec {
                label: "smile".into(),
                frames: Some(10),
                ..Default::default()
            };
            f(&mut s);
            s
        };
        let p = resolve(spec(&|_| {}), &info, &t, 1000).unwrap();
        assert_eq!((p.frames, p.fps, p.intensity), (10, 30.0, 1.0));
        let p = resolve(
            spec(&|s| {
                s.frames = None;
                s.duration = Some(1.0);
                s.fps = Some(24.0);
            }),
            &info,
            &t,
            1000,
        )
        .unwrap();
        assert_eq!(p.frames, 25);
        type Edit<'a> = &'a dyn Fn(&mut RequestSpec);
        let cases: [(Edit, &str); 9] = [
            (&|s| s.label = "grin".into(), "label"),
            (&|s| s.fps = Some(0.0), "fps"),
            (&|s| s.frames = Some(101), "frames"),
            (&|s| s.frames = Some(1), "frames"),
            (&|s| s.duration = Some(1.0), "frames"),
            (&|s| s.intensity = Some(2.5), "intensity"),
            (&|s| s.neutral = Some(vec![[0.0; 3]; 3]), "neutral"),
            (
                &|s| s.neutral = Some(t.vertices.iter().map(|v| v.map(|x| x * 10.0)).collect()),
                "neutral",
            ),
            (
                &|s| s.neutral = Some(t.vertices.iter().map(|v| v.map(|x| x + 5.0)).collect()),
                "neutral",
            ),
        ];
        for (edit, want) in cases {
            let got = resolve(spec(edit), &info, &t, 1000).unwrap_err();
            assert_eq!(field(got), want);
        }
        // A face's own limit lowers the model's.
        let got = resolve(spec(&|s| s.frames = Some(50)), &info, &t, 20).unwrap_err();
        assert_eq!(got.to_string(), "frames must be within 2..=20, got 50");
    }

    #[test]
    fn validate_and_resolve_agree() {
        let (info, t) = (info(), template());
        let spec = RequestSpec {
            label: "smile".into(),
            frames: Some(10),
            intensity: Some(3.0),
            ..Default::default()
        };
        let from_resolve = resolve(spec, &info, &t, usize::MAX).unwrap_err();
        let params = GenerateParams {
            label: "smile".into(),
            profile: Profile::Return,
            frames: 10,
            fps: 30.0,
            neutral: None,
            intensity: 3.0,
            output: OutputKind::Positions,
            include_landmarks: false,
            controls: Default::default(),
        };
        assert_eq!(validate(&params, &info, &t).unwrap_err(), from_resolve);
        assert_eq!(
            from_resolve.to_string(),
            "intensity must be within 0..=2, got 3"
        );
    }
}
