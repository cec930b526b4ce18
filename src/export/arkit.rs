//! ARKit-52 curve outputs: the `arkit` JSON document, its NDJSON form (one line of 52 weights per
//! frame), and Live Link Face's CSV (`livelink-csv`), which Unreal's Live Link Face importer reads.
//! Names are camelCase in JSON and PascalCase in the CSV; see `docs/formats.md`.

use super::ExportError;
use crate::arkit::{LIVE_LINK_ROTATIONS, pascal_case};
use crate::core::RigFrame;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// What a curve sequence is (the JSON document's fields and the NDJSON header line).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CurveHeader {
    /// Always `arkit`.
    pub rig: String,
    /// Name of the model (bundle) that generated the sequence.
    pub model: String,
    /// Expression label.
    pub label: String,
    /// Motion profile: `return` or `hold`.
    pub profile: String,
    /// Frames per second; frame `i` is at time `i / fps`.
    pub fps: f32,
    /// The 52 ARKit blendshape names (camelCase), in Live Link Face's order.
    pub names: Vec<String>,
}

/// `format: arkit`: the whole sequence's curves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ArkitDocument {
    /// Always `arkit`.
    pub rig: String,
    pub model: String,
    pub label: String,
    /// `return` or `hold`.
    pub profile: String,
    /// Frames per second; frame `i` is at time `i / fps`.
    pub fps: f32,
    /// The 52 ARKit blendshape names (camelCase), in Live Link Face's order.
    pub names: Vec<String>,
    /// Per frame, the 52 weights in [0, 1], in `names` order.
    pub frames: Vec<Vec<f32>>,
    /// Per frame, the RMS distance (mm) over the vertices between the generated frame and the
    /// blendshape fit.
    pub residual_mm: Vec<f32>,
}

impl ArkitDocument {
    pub fn new(header: CurveHeader, frames: &[RigFrame]) -> Self {
        Self {
            rig: header.rig,
            model: header.model,
            label: header.label,
            profile: header.profile,
            fps: header.fps,
            names: header.names,
            frames: frames.iter().map(|f| f.weights.clone()).collect(),
            residual_mm: frames.iter().map(|f| f.residual_mm).collect(),
        }
    }
}

/// One frame line of the NDJSON form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CurveLine {
    pub frame: usize,
    /// `frame / fps`, seconds.
    pub time: f32,
    /// The 52 weights in [0, 1].
    pub weights: Vec<f32>,
    /// RMS distance (mm) between the frame and its fit.
    pub residual_mm: f32,
}

/// The NDJSON form's header line.
pub fn header_line(header: &CurveHeader) -> Result<Vec<u8>, ExportError> {
    json_line(header)
}

/// The NDJSON form's line for frame `index`.
pub fn frame_line(index: usize, fps: f32, frame: &RigFrame) -> Result<Vec<u8>, ExportError> {
    json_line(&CurveLine {
        frame: index,
        time: index as f32 / fps,
        weights: frame.weights.clone(),
        residual_mm: frame.residual_mm,
    })
}

fn json_line<T: Serialize>(value: &T) -> Result<Vec<u8>, ExportError> {
    let mut line = serde_json::to_vec(value)?;
    line.push(b'\n');
    Ok(line)
}

/// Live Link Face's timecode `HH:MM:SS:FF.mmm` of frame `index` at `fps` (`FF` the frame within
/// the second, `mmm` thousandths of a frame, non-zero only for fractional frame rates).
pub fn timecode(index: usize, fps: f32) -> String {
    let fps = f64::from(fps);
    let frames = index as f64;
    let seconds = (frames / fps + 1e-9).floor();
    let within = (frames - seconds * fps).max(0.0);
    let ff = (within + 1e-9).floor();
    let milli = (((within - ff) * 1000.0).round() as u64).min(999);
    let s = seconds as u64;
    format!(
        "{:02}:{:02}:{:02}:{:02}.{:03}",
        s / 3600,
        (s / 60) % 60,
        s % 60,
        ff as u64,
        milli
    )
}

/// Live Link Face's CSV header: `Timecode,BlendShapeCount`, the shapes in PascalCase, the 9 head
/// and eye rotations.
pub fn live_link_header(names: &[&str]) -> String {
    let mut columns = vec!["Timecode".to_string(), "BlendShapeCount".to_string()];
    columns.extend(names.iter().map(|n| pascal_case(n)));
    columns.extend(LIVE_LINK_ROTATIONS.iter().map(|s| s.to_string()));
    columns.join(",")
}

/// The whole CSV: the header, then one row per frame (rotations written as 0).
pub fn live_link_csv(names: &[&str], fps: f32, frames: &[RigFrame]) -> Result<String, ExportError> {
    if !(fps.is_finite() && fps > 0.0) {
        return Err(ExportError::Invalid(format!("fps {fps} is not positive")));
    }
    let count = names.len() + LIVE_LINK_ROTATIONS.len();
    let mut out = live_link_header(names);
    out.push('\n');
    for (i, frame) in frames.iter().enumerate() {
        if frame.weights.len() != names.len() {
            return Err(ExportError::Invalid(format!(
                "frame {i} has {} weights for {} names",
                frame.weights.len(),
                names.len()
            )));
        }
        out.push_str(&timecode(i, fps));
        out.push_str(&format!(",{count}"));
        for w in &frame.weights {
            out.push_str(&format!(",{w:.6}"));
        }
        for _ in LIVE_LINK_ROTATIONS {
            out.push_str(",0");
        }
        out.push('\n');
    }
    Ok(out)
}

/// The frame position (in frames) of a Live Link timecode at `fps`, for readers and tests.
pub fn parse_timecode(text: &str, fps: f32) -> Result<f64, ExportError> {
    let bad = || ExportError::Malformed(format!("timecode `{text}` is not HH:MM:SS:FF.mmm"));
    let parts: Vec<&str> = text.split(':').collect();
    let [h, m, s, f] = parts.as_slice() else {
        return Err(bad());
    };
    let (ff, milli) = f.split_once('.').ok_or_else(bad)?;
    let num = |x: &str| x.parse::<u64>().map_err(|_| bad());
    let seconds = num(h)? * 3600 + num(m)? * 60 + num(s)?;
    Ok(seconds as f64 * f64::from(fps) + num(ff)? as f64 + num(milli)? as f64 / 1000.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arkit::ARKIT_NAMES;

    #[test]
    fn timecodes_count_frames_within_the_second() {
        assert_eq!(timecode(0, 30.0), "00:00:00:00.000");
        assert_eq!(timecode(29, 30.0), "00:00:00:29.000");
        assert_eq!(timecode(30, 30.0), "00:00:01:00.000");
        assert_eq!(timecode(60 * 24 + 5, 24.0), "00:01:00:05.000");
        assert_eq!(timecode(3 * 3600 * 60, 60.0), "03:00:00:00.000");
        let t = timecode(1, 29.97);
        assert_eq!(t, "00:00:00:01.000");
        // frame 30 at 29.97 fps is 1.001 s: the second's first frame and 0.03 of a frame
        assert_eq!(timecode(30, 29.97), "00:00:01:00.030");
        for i in [0, 1, 29, 30, 31, 1799, 1800] {
            let back = parse_timecode(&timecode(i, 29.97), 29.97).unwrap();
            assert!((back - i as f64).abs() < 1e-3, "{i} -> {back}");
        }
        assert!(parse_timecode("00:00:01", 30.0).is_err());
    }

    #[test]
    fn csv_has_live_link_columns() {
        let frames = vec![
            RigFrame {
                weights: vec![0.0; 52],
                residual_mm: 0.0,
            },
            RigFrame {
                weights: (0..52).map(|j| j as f32 / 51.0).collect(),
                residual_mm: 0.1,
            },
        ];
        let csv = live_link_csv(&ARKIT_NAMES, 30.0, &frames).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        let header: Vec<&str> = lines[0].split(',').collect();
        assert_eq!(header.len(), 2 + 61);
        assert_eq!(
            &header[..4],
            [
                "Timecode",
                "BlendShapeCount",
                "EyeBlinkLeft",
                "EyeLookDownLeft"
            ]
        );
        assert_eq!(header[53], "TongueOut");
        assert_eq!(header[54], "HeadYaw");
        assert_eq!(header[62], "RightEyeRoll");
        let row: Vec<&str> = lines[2].split(',').collect();
        assert_eq!(row.len(), header.len());
        assert_eq!(row[..2], ["00:00:00:01.000", "61"]);
        assert_eq!(row[53], "1.000000");
        let short = [RigFrame {
            weights: vec![0.0; 3],
            residual_mm: 0.0,
        }];
        assert!(live_link_csv(&ARKIT_NAMES, 30.0, &short).is_err());
        assert!(live_link_csv(&ARKIT_NAMES, 0.0, &frames).is_err());
    }
}
