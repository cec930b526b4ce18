//! A whole sequence as one JSON document: `{"header": {...}, "frames": [{...}, ...]}`.

use super::{ExportError, FrameRecord, Sequence, SequenceHeader};
use crate::core::Frame;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The JSON document of a generated sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SequenceDocument {
    pub header: SequenceHeader,
    pub frames: Vec<FrameRecord>,
}

#[derive(Serialize)]
struct FrameRef<'a> {
    frame: usize,
    time: f32,
    values: &'a [[f32; 3]],
    #[serde(skip_serializing_if = "Option::is_none")]
    landmarks: Option<&'a [[f32; 3]]>,
}

#[derive(Serialize)]
struct DocumentRef<'a> {
    header: &'a SequenceHeader,
    frames: Vec<FrameRef<'a>>,
}

/// Serialise a sequence as one JSON document (no copy of the frames).
pub fn to_vec(header: &SequenceHeader, frames: &[Frame]) -> Result<Vec<u8>, ExportError> {
    check(header, frames)?;
    let document = DocumentRef {
        header,
        frames: frames
            .iter()
            .map(|f| FrameRef {
                frame: f.index,
                time: f.time,
                values: &f.values,
                landmarks: f.landmarks.as_deref(),
            })
            .collect(),
    };
    Ok(serde_json::to_vec(&document)?)
}

/// Parse a JSON document back into a sequence.
pub fn from_slice(bytes: &[u8]) -> Result<Sequence, ExportError> {
    let document: SequenceDocument = serde_json::from_slice(bytes)?;
    let frames: Vec<Frame> = document
        .frames
        .into_iter()
        .map(FrameRecord::into_frame)
        .collect();
    check(&document.header, &frames)?;
    Ok(Sequence {
        header: document.header,
        frames,
    })
}

fn check(header: &SequenceHeader, frames: &[Frame]) -> Result<(), ExportError> {
    if frames.len() != header.frames {
        return Err(ExportError::Invalid(format!(
            "header says {} frames, {} given",
            header.frames,
            frames.len()
        )));
    }
    for (i, frame) in frames.iter().enumerate() {
        if frame.index != i || frame.values.len() != header.vertex_count {
            return Err(ExportError::Invalid(format!(
                "frame {i} (index {}) has {} values, expected {}",
                frame.index,
                frame.values.len(),
                header.vertex_count
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn document_round_trips_and_checks_counts() {
        let header = SequenceHeader {
            model: "m".into(),
            label: "sad".into(),
            profile: "hold".into(),
            frames: 2,
            fps: 25.0,
            vertex_count: 1,
            landmark_count: 1,
            output: "displacements".into(),
            units: "mm".into(),
        };
        let frames: Vec<Frame> = (0..2)
            .map(|i| Frame {
                index: i,
                time: i as f32 / 25.0,
                values: vec![[i as f32, 0.5, -0.5]],
                landmarks: Some(vec![[1.0, 2.0, 3.0]]),
            })
            .collect();
        let bytes = to_vec(&header, &frames).unwrap();
        let back = from_slice(&bytes).unwrap();
        assert_eq!(back.header, header);
        assert_eq!(back.frames, frames);
        assert!(to_vec(&header, &frames[..1]).is_err());
    }
}
