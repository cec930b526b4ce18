//! NDJSON sequences (`application/x-ndjson`): a header line, one line per frame as soon as it is
//! produced, and a final `{"done":true,"frames":n}` line; an error is an `{"error":{...}}` line.

use super::{ErrorDetail, ExportError, FrameRecord, SequenceHeader};
use crate::core::Frame;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use utoipa::ToSchema;

/// The last line of a complete stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct DoneLine {
    /// Always `true`.
    pub done: bool,
    /// Frames sent.
    pub frames: usize,
}

/// An error line (mid-stream failure).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ErrorLine {
    pub error: ErrorDetail,
}

/// A frame borrowed for serialisation (no copy of the vertex data).
#[derive(Serialize)]
struct FrameLineRef<'a> {
    frame: usize,
    time: f32,
    values: &'a [[f32; 3]],
    #[serde(skip_serializing_if = "Option::is_none")]
    landmarks: Option<&'a [[f32; 3]]>,
}

fn line<T: Serialize>(value: &T) -> Result<Vec<u8>, ExportError> {
    let mut out = serde_json::to_vec(value)?;
    out.push(b'\n');
    Ok(out)
}

/// The header line, newline included.
pub fn header_line(header: &SequenceHeader) -> Result<Vec<u8>, ExportError> {
    line(header)
}

/// A frame line, newline included.
pub fn frame_line(frame: &Frame) -> Result<Vec<u8>, ExportError> {
    line(&FrameLineRef {
        frame: frame.index,
        time: frame.time,
        values: &frame.values,
        landmarks: frame.landmarks.as_deref(),
    })
}

/// The final line, newline included.
pub fn done_line(frames: usize) -> Vec<u8> {
    format!("{{\"done\":true,\"frames\":{frames}}}\n").into_bytes()
}

/// An error line, newline included.
pub fn error_line(error: &ErrorDetail) -> Vec<u8> {
    let body = ErrorLine {
        error: error.clone(),
    };
    // Serialising a struct of strings cannot fail; fall back to a fixed line all the same.
    line(&body)
        .unwrap_or_else(|_| b"{\"error\":{\"type\":\"internal\",\"message\":\"error\"}}\n".to_vec())
}

/// Writes an NDJSON sequence to any writer (files, pipes).
pub struct NdjsonWriter<W: Write> {
    inner: W,
    frames: usize,
}

impl<W: Write> NdjsonWriter<W> {
    /// Write the header line.
    pub fn new(mut inner: W, header: &SequenceHeader) -> Result<Self, ExportError> {
        inner.write_all(&header_line(header)?)?;
        Ok(Self { inner, frames: 0 })
    }

    pub fn write_frame(&mut self, frame: &Frame) -> Result<(), ExportError> {
        self.inner.write_all(&frame_line(frame)?)?;
        self.frames += 1;
        Ok(())
    }

    pub fn write_error(&mut self, error: &ErrorDetail) -> Result<(), ExportError> {
        self.inner.write_all(&error_line(error))?;
        Ok(())
    }

    /// Write the done line, flush and give the writer back.
    pub fn finish(mut self) -> Result<W, ExportError> {
        self.inner.write_all(&done_line(self.frames))?;
        self.inner.flush()?;
        Ok(self.inner)
    }
}

/// An NDJSON sequence read back.
#[derive(Debug, Clone, PartialEq)]
pub struct NdjsonSequence {
    pub header: SequenceHeader,
    pub frames: Vec<Frame>,
    /// Frames claimed by the done line; `None` when the stream has no done line (cut short or failed).
    pub done: Option<usize>,
    pub error: Option<ErrorDetail>,
}

/// Read a whole NDJSON sequence, checking that frames come in order.
pub fn read_sequence<R: BufRead>(reader: R) -> Result<NdjsonSequence, ExportError> {
    let mut lines = reader.lines();
    let first = lines
        .next()
        .ok_or_else(|| ExportError::Malformed("empty NDJSON stream".into()))??;
    let header: SequenceHeader = serde_json::from_str(&first)?;
    let mut sequence = NdjsonSequence {
        header,
        frames: Vec::new(),
        done: None,
        error: None,
    };
    for text in lines {
        let text = text?;
        if text.trim().is_empty() {
            continue;
        }
        if sequence.done.is_some() {
            return Err(ExportError::Malformed("line after the done line".into()));
        }
        read_line(&text, &mut sequence)?;
    }
    Ok(sequence)
}

fn read_line(text: &str, sequence: &mut NdjsonSequence) -> Result<(), ExportError> {
    let value: serde_json::Value = serde_json::from_str(text)?;
    if value.get("done").is_some() {
        let done: DoneLine = serde_json::from_value(value)?;
        if done.frames != sequence.frames.len() {
            return Err(ExportError::Malformed(format!(
                "done line says {} frames, {} were sent",
                done.frames,
                sequence.frames.len()
            )));
        }
        sequence.done = Some(done.frames);
    } else if value.get("error").is_some() {
        sequence.error = Some(serde_json::from_value::<ErrorLine>(value)?.error);
    } else {
        let record: FrameRecord = serde_json::from_value(value)?;
        if record.frame != sequence.frames.len() {
            return Err(ExportError::Malformed(format!(
                "frame {} where {} was expected",
                record.frame,
                sequence.frames.len()
            )));
        }
        sequence.frames.push(record.into_frame());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(frames: usize) -> SequenceHeader {
        SequenceHeader {
            model: "m".into(),
            label: "happy".into(),
            profile: "return".into(),
            frames,
            fps: 30.0,
            vertex_count: 2,
            landmark_count: 0,
            output: "positions".into(),
            units: "cm".into(),
        }
    }

    fn frame(i: usize) -> Frame {
        Frame {
            index: i,
            time: i as f32 / 30.0,
            values: vec![[0.1, 0.2, 0.3 * i as f32], [1e-7, -3.5, 7.25]],
            landmarks: None,
        }
    }

    #[test]
    fn writes_lines_that_read_back_exactly() {
        let mut writer = NdjsonWriter::new(Vec::new(), &header(3)).unwrap();
        for i in 0..3 {
            writer.write_frame(&frame(i)).unwrap();
        }
        let bytes = writer.finish().unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert_eq!(text.lines().count(), 5);
        assert_eq!(text.lines().last().unwrap(), r#"{"done":true,"frames":3}"#);
        assert!(
            text.lines()
                .nth(1)
                .unwrap()
                .starts_with(r#"{"frame":0,"time":0.0,"values":[[0.1,0.2,0.0]"#)
        );
        let back = read_sequence(bytes.as_slice()).unwrap();
        assert_eq!(back.header, header(3));
        assert_eq!(back.frames, (0..3).map(frame).collect::<Vec<_>>());
        assert_eq!(back.done, Some(3));
    }

    #[test]
    fn error_line_and_missing_done_are_reported() {
        let mut bytes = header_line(&header(3)).unwrap();
        bytes.extend(frame_line(&frame(0)).unwrap());
        let detail = ErrorDetail {
            kind: "internal".into(),
            message: "boom".into(),
            field: None,
        };
        bytes.extend(error_line(&detail));
        let back = read_sequence(bytes.as_slice()).unwrap();
        assert_eq!(back.frames.len(), 1);
        assert_eq!(back.done, None);
        assert_eq!(back.error, Some(detail));
    }

    #[test]
    fn out_of_order_frames_are_malformed() {
        let mut bytes = header_line(&header(3)).unwrap();
        bytes.extend(frame_line(&frame(1)).unwrap());
        assert!(matches!(
            read_sequence(bytes.as_slice()),
            Err(ExportError::Malformed(_))
        ));
    }
}
