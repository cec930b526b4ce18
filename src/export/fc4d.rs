//! The FC4D binary stream (`docs/formats.md`), little-endian.
//!
//! Header: `b"FC4D"`, u16 version (1), u16 flags (bit 0 displacements, bit 1 landmarks present,
//! bit 2 f16 values), u32 vertex count, u32 landmark count, u32 frame count, f32 fps. Then records,
//! each a u8 tag: 1 frame (u32 index, V*3 values as f32 or f16, then L*3 f32 landmarks if flagged),
//! 2 error (u32 length + UTF-8 error JSON), 3 end (u32 frames sent). A stream that ends without
//! its end record was cut short.

use crate::core::{Frame, OutputKind};
use std::io::{self, Read, Write};

pub const MAGIC: [u8; 4] = *b"FC4D";
pub const VERSION: u16 = 1;
pub const FLAG_DISPLACEMENTS: u16 = 1 << 0;
pub const FLAG_LANDMARKS: u16 = 1 << 1;
pub const FLAG_F16: u16 = 1 << 2;
const KNOWN_FLAGS: u16 = FLAG_DISPLACEMENTS | FLAG_LANDMARKS | FLAG_F16;
pub const TAG_FRAME: u8 = 1;
pub const TAG_ERROR: u8 = 2;
pub const TAG_END: u8 = 3;
/// Bytes in the header.
pub const HEADER_LEN: usize = 24;
/// Readers refuse headers that claim more vertices than this (a guard against absurd allocations).
pub const MAX_VERTICES: u32 = 1 << 24;
/// Readers refuse headers that claim more landmarks than this.
pub const MAX_LANDMARKS: u32 = 1 << 16;
/// Readers refuse error records longer than this.
pub const MAX_ERROR_LEN: u32 = 1 << 20;

/// Why an FC4D stream could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum Fc4dError {
    #[error("not an FC4D stream (magic {0:?})")]
    BadMagic([u8; 4]),
    #[error("unsupported FC4D version {0}")]
    UnsupportedVersion(u16),
    #[error("unknown FC4D flags {0:#06x}")]
    UnknownFlags(u16),
    #[error("FC4D header field {field} out of range: {value}")]
    HeaderRange { field: &'static str, value: u64 },
    #[error("FC4D stream truncated inside {what}")]
    Truncated { what: &'static str },
    #[error("unknown FC4D record tag {0}")]
    UnknownTag(u8),
    #[error("FC4D frame index {found} where {expected} was expected")]
    FrameIndex { expected: u32, found: u32 },
    #[error("FC4D stream has more frames than its header's {0}")]
    TooManyFrames(u32),
    #[error("FC4D end record says {claimed} frames but {seen} were sent")]
    EndCount { claimed: u32, seen: u32 },
    #[error("FC4D error record is not UTF-8")]
    BadErrorText,
    #[error("bytes after the FC4D end record")]
    TrailingData,
    #[error("frame has {found} vertices, the stream {expected}")]
    VertexCount { expected: usize, found: usize },
    #[error("frame has {found} landmarks, the stream {expected}")]
    LandmarkCount { expected: usize, found: usize },
    #[error("i/o error: {0}")]
    Io(io::Error),
}

/// The header of an FC4D stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fc4dHeader {
    pub flags: u16,
    pub vertex_count: u32,
    pub landmark_count: u32,
    pub frame_count: u32,
    pub fps: f32,
}

impl Fc4dHeader {
    /// A header for `frame_count` frames of `vertex_count` vertices; `landmark_count` is `Some`
    /// when frames carry landmarks.
    pub fn new(
        vertex_count: u32,
        landmark_count: Option<u32>,
        frame_count: u32,
        fps: f32,
        output: OutputKind,
        f16_values: bool,
    ) -> Self {
        let mut flags = 0;
        if output == OutputKind::Displacements {
            flags |= FLAG_DISPLACEMENTS;
        }
        if landmark_count.is_some() {
            flags |= FLAG_LANDMARKS;
        }
        if f16_values {
            flags |= FLAG_F16;
        }
        Self {
            flags,
            vertex_count,
            landmark_count: landmark_count.unwrap_or(0),
            frame_count,
            fps,
        }
    }

    pub fn displacements(&self) -> bool {
        self.flags & FLAG_DISPLACEMENTS != 0
    }

    pub fn has_landmarks(&self) -> bool {
        self.flags & FLAG_LANDMARKS != 0
    }

    pub fn f16_values(&self) -> bool {
        self.flags & FLAG_F16 != 0
    }

    /// What the frames' values hold.
    pub fn output(&self) -> OutputKind {
        if self.displacements() {
            OutputKind::Displacements
        } else {
            OutputKind::Positions
        }
    }

    /// Landmarks per frame record (0 when not flagged).
    pub fn landmarks_per_frame(&self) -> usize {
        if self.has_landmarks() {
            self.landmark_count as usize
        } else {
            0
        }
    }

    /// Bytes of one frame record, tag included.
    pub fn frame_record_len(&self) -> usize {
        let value_size = if self.f16_values() { 2 } else { 4 };
        1 + 4 + self.vertex_count as usize * 3 * value_size + self.landmarks_per_frame() * 12
    }

    /// The header's 24 bytes.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut out = [0u8; HEADER_LEN];
        out[0..4].copy_from_slice(&MAGIC);
        out[4..6].copy_from_slice(&VERSION.to_le_bytes());
        out[6..8].copy_from_slice(&self.flags.to_le_bytes());
        out[8..12].copy_from_slice(&self.vertex_count.to_le_bytes());
        out[12..16].copy_from_slice(&self.landmark_count.to_le_bytes());
        out[16..20].copy_from_slice(&self.frame_count.to_le_bytes());
        out[20..24].copy_from_slice(&self.fps.to_le_bytes());
        out
    }

    /// Parse and check a header's 24 bytes.
    pub fn decode(bytes: &[u8; HEADER_LEN]) -> Result<Self, Fc4dError> {
        let magic = [bytes[0], bytes[1], bytes[2], bytes[3]];
        if magic != MAGIC {
            return Err(Fc4dError::BadMagic(magic));
        }
        let version = u16::from_le_bytes([bytes[4], bytes[5]]);
        if version != VERSION {
            return Err(Fc4dError::UnsupportedVersion(version));
        }
        let flags = u16::from_le_bytes([bytes[6], bytes[7]]);
        if flags & !KNOWN_FLAGS != 0 {
            return Err(Fc4dError::UnknownFlags(flags));
        }
        let word = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let header = Self {
            flags,
            vertex_count: word(8),
            landmark_count: word(12),
            frame_count: word(16),
            fps: f32::from_le_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]),
        };
        header.check_ranges()?;
        Ok(header)
    }

    fn check_ranges(&self) -> Result<(), Fc4dError> {
        if self.vertex_count > MAX_VERTICES {
            return Err(Fc4dError::HeaderRange {
                field: "vertex count",
                value: self.vertex_count.into(),
            });
        }
        if self.landmark_count > MAX_LANDMARKS {
            return Err(Fc4dError::HeaderRange {
                field: "landmark count",
                value: self.landmark_count.into(),
            });
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return Err(Fc4dError::HeaderRange {
                field: "fps",
                value: self.fps.to_bits().into(),
            });
        }
        Ok(())
    }
}

/// Append one frame record to `out`, checking the frame against the header.
pub fn encode_frame(
    header: &Fc4dHeader,
    frame: &Frame,
    out: &mut Vec<u8>,
) -> Result<(), Fc4dError> {
    let vertex_count = header.vertex_count as usize;
    if frame.values.len() != vertex_count {
        return Err(Fc4dError::VertexCount {
            expected: vertex_count,
            found: frame.values.len(),
        });
    }
    let landmarks = landmarks_for(header, frame)?;
    let index =
        u32::try_from(frame.index).map_err(|_| Fc4dError::TooManyFrames(header.frame_count))?;
    out.reserve(header.frame_record_len());
    out.push(TAG_FRAME);
    out.extend_from_slice(&index.to_le_bytes());
    if header.f16_values() {
        for value in frame.values.iter().flatten() {
            out.extend_from_slice(&half::f16::from_f32(*value).to_le_bytes());
        }
    } else {
        for value in frame.values.iter().flatten() {
            out.extend_from_slice(&value.to_le_bytes());
        }
    }
    for value in landmarks.iter().flatten() {
        out.extend_from_slice(&value.to_le_bytes());
    }
    Ok(())
}

fn landmarks_for<'a>(header: &Fc4dHeader, frame: &'a Frame) -> Result<&'a [[f32; 3]], Fc4dError> {
    if !header.has_landmarks() {
        return Ok(&[]);
    }
    let expected = header.landmark_count as usize;
    let landmarks = frame.landmarks.as_deref().unwrap_or(&[]);
    if landmarks.len() != expected {
        return Err(Fc4dError::LandmarkCount {
            expected,
            found: landmarks.len(),
        });
    }
    Ok(landmarks)
}

/// Append an error record (UTF-8 error JSON) to `out`.
pub fn encode_error(error_json: &str, out: &mut Vec<u8>) {
    let mut len = error_json.len().min(MAX_ERROR_LEN as usize);
    while !error_json.is_char_boundary(len) {
        len -= 1;
    }
    out.push(TAG_ERROR);
    out.extend_from_slice(&(len as u32).to_le_bytes());
    out.extend_from_slice(&error_json.as_bytes()[..len]);
}

/// Append the end record (frames sent) to `out`.
pub fn encode_end(frames_sent: u32, out: &mut Vec<u8>) {
    out.push(TAG_END);
    out.extend_from_slice(&frames_sent.to_le_bytes());
}

/// Writes an FC4D stream incrementally: the header at creation, then frame by frame.
pub struct Fc4dWriter<W: Write> {
    inner: W,
    header: Fc4dHeader,
    frames_sent: u32,
    buffer: Vec<u8>,
}

impl<W: Write> Fc4dWriter<W> {
    /// Write the header and get ready for frames.
    pub fn new(mut inner: W, header: Fc4dHeader) -> Result<Self, Fc4dError> {
        inner.write_all(&header.encode()).map_err(Fc4dError::Io)?;
        Ok(Self {
            inner,
            header,
            frames_sent: 0,
            buffer: Vec::new(),
        })
    }

    pub fn header(&self) -> &Fc4dHeader {
        &self.header
    }

    /// Write the next frame; frames go in order from index 0.
    pub fn write_frame(&mut self, frame: &Frame) -> Result<(), Fc4dError> {
        if self.frames_sent >= self.header.frame_count {
            return Err(Fc4dError::TooManyFrames(self.header.frame_count));
        }
        if frame.index != self.frames_sent as usize {
            return Err(Fc4dError::FrameIndex {
                expected: self.frames_sent,
                found: frame.index as u32,
            });
        }
        self.buffer.clear();
        encode_frame(&self.header, frame, &mut self.buffer)?;
        self.inner.write_all(&self.buffer).map_err(Fc4dError::Io)?;
        self.frames_sent += 1;
        Ok(())
    }

    /// Write an error record (the stream should then be finished).
    pub fn write_error(&mut self, error_json: &str) -> Result<(), Fc4dError> {
        self.buffer.clear();
        encode_error(error_json, &mut self.buffer);
        self.inner.write_all(&self.buffer).map_err(Fc4dError::Io)
    }

    /// Write the end record, flush, and give the writer back.
    pub fn finish(mut self) -> Result<W, Fc4dError> {
        self.buffer.clear();
        encode_end(self.frames_sent, &mut self.buffer);
        self.inner.write_all(&self.buffer).map_err(Fc4dError::Io)?;
        self.inner.flush().map_err(Fc4dError::Io)?;
        Ok(self.inner)
    }
}

/// One record of an FC4D stream.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// A frame; `time` is `index / fps`.
    Frame(Frame),
    /// The server's error JSON (`{"error": {...}}`).
    Error(String),
    /// The end record with the number of frames sent.
    End { frames_sent: u32 },
}

/// Reads and validates an FC4D stream record by record.
pub struct Fc4dReader<R: Read> {
    inner: R,
    header: Fc4dHeader,
    frames_seen: u32,
    ended: bool,
}

impl<R: Read> Fc4dReader<R> {
    /// Read and check the header.
    pub fn new(mut inner: R) -> Result<Self, Fc4dError> {
        let mut bytes = [0u8; HEADER_LEN];
        read_exact(&mut inner, &mut bytes, "header")?;
        let header = Fc4dHeader::decode(&bytes)?;
        Ok(Self {
            inner,
            header,
            frames_seen: 0,
            ended: false,
        })
    }

    pub fn header(&self) -> &Fc4dHeader {
        &self.header
    }

    /// The next record; `None` once the end record has been read and nothing follows it.
    pub fn next_record(&mut self) -> Result<Option<Record>, Fc4dError> {
        if self.ended {
            return self.expect_eof().map(|()| None);
        }
        let mut tag = [0u8; 1];
        read_exact(&mut self.inner, &mut tag, "end record")?;
        match tag[0] {
            TAG_FRAME => self.read_frame().map(|f| Some(Record::Frame(f))),
            TAG_ERROR => self.read_error().map(|e| Some(Record::Error(e))),
            TAG_END => self
                .read_end()
                .map(|n| Some(Record::End { frames_sent: n })),
            other => Err(Fc4dError::UnknownTag(other)),
        }
    }

    fn read_frame(&mut self) -> Result<Frame, Fc4dError> {
        let index = read_u32(&mut self.inner, "frame")?;
        if self.frames_seen >= self.header.frame_count {
            return Err(Fc4dError::TooManyFrames(self.header.frame_count));
        }
        if index != self.frames_seen {
            return Err(Fc4dError::FrameIndex {
                expected: self.frames_seen,
                found: index,
            });
        }
        let values = self.read_values()?;
        let landmarks = if self.header.has_landmarks() {
            Some(read_f32_triples(
                &mut self.inner,
                self.header.landmark_count as usize,
            )?)
        } else {
            None
        };
        self.frames_seen += 1;
        Ok(Frame {
            index: index as usize,
            time: index as f32 / self.header.fps,
            values,
            landmarks,
        })
    }

    fn read_values(&mut self) -> Result<Vec<[f32; 3]>, Fc4dError> {
        let count = self.header.vertex_count as usize;
        if !self.header.f16_values() {
            return read_f32_triples(&mut self.inner, count);
        }
        let bytes = read_present(&mut self.inner, count * 6, "frame")?;
        let half_at =
            |i: usize| half::f16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]).to_f32();
        Ok((0..count)
            .map(|v| [half_at(3 * v), half_at(3 * v + 1), half_at(3 * v + 2)])
            .collect())
    }

    fn read_error(&mut self) -> Result<String, Fc4dError> {
        let len = read_u32(&mut self.inner, "error record")?;
        if len > MAX_ERROR_LEN {
            return Err(Fc4dError::HeaderRange {
                field: "error length",
                value: len.into(),
            });
        }
        let bytes = read_present(&mut self.inner, len as usize, "error record")?;
        String::from_utf8(bytes).map_err(|_| Fc4dError::BadErrorText)
    }

    fn read_end(&mut self) -> Result<u32, Fc4dError> {
        let claimed = read_u32(&mut self.inner, "end record")?;
        if claimed != self.frames_seen {
            return Err(Fc4dError::EndCount {
                claimed,
                seen: self.frames_seen,
            });
        }
        self.ended = true;
        Ok(claimed)
    }

    fn expect_eof(&mut self) -> Result<(), Fc4dError> {
        let mut probe = [0u8; 1];
        loop {
            match self.inner.read(&mut probe) {
                Ok(0) => return Ok(()),
                Ok(_) => return Err(Fc4dError::TrailingData),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(Fc4dError::Io(e)),
            }
        }
    }
}

/// A whole FC4D stream read into memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Fc4dStream {
    pub header: Fc4dHeader,
    pub frames: Vec<Frame>,
    /// The error JSON, when the stream carried an error record.
    pub error: Option<String>,
    /// Frames sent, from the end record.
    pub frames_sent: u32,
}

/// Read a complete stream: every record up to and including the end record.
pub fn read_stream<R: Read>(reader: R) -> Result<Fc4dStream, Fc4dError> {
    let mut reader = Fc4dReader::new(reader)?;
    let mut frames = Vec::new();
    let mut error = None;
    loop {
        match reader.next_record()? {
            Some(Record::Frame(frame)) => frames.push(frame),
            Some(Record::Error(text)) => error = Some(text),
            Some(Record::End { frames_sent }) => {
                reader.expect_eof()?;
                return Ok(Fc4dStream {
                    header: *reader.header(),
                    frames,
                    error,
                    frames_sent,
                });
            }
            // `next_record` yields `None` only after an end record, returned on above.
            None => return Err(Fc4dError::Truncated { what: "end record" }),
        }
    }
}

fn read_exact<R: Read>(
    reader: &mut R,
    buf: &mut [u8],
    what: &'static str,
) -> Result<(), Fc4dError> {
    reader.read_exact(buf).map_err(|e| match e.kind() {
        io::ErrorKind::UnexpectedEof => Fc4dError::Truncated { what },
        _ => Fc4dError::Io(e),
    })
}

fn read_u32<R: Read>(reader: &mut R, what: &'static str) -> Result<u32, Fc4dError> {
    let mut bytes = [0u8; 4];
    read_exact(reader, &mut bytes, what)?;
    Ok(u32::from_le_bytes(bytes))
}

/// Exactly `len` bytes, allocated as they arrive: a header may declare sizes the stream does not
/// hold, so the buffer grows with the bytes present instead of being sized from the header.
fn read_present<R: Read>(
    reader: &mut R,
    len: usize,
    what: &'static str,
) -> Result<Vec<u8>, Fc4dError> {
    let mut bytes = Vec::new();
    reader
        .by_ref()
        .take(len as u64)
        .read_to_end(&mut bytes)
        .map_err(Fc4dError::Io)?;
    if bytes.len() < len {
        return Err(Fc4dError::Truncated { what });
    }
    Ok(bytes)
}

fn read_f32_triples<R: Read>(reader: &mut R, count: usize) -> Result<Vec<[f32; 3]>, Fc4dError> {
    let bytes = read_present(reader, count * 12, "frame")?;
    Ok(bytes
        .chunks_exact(12)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(index: usize, v: usize, landmarks: Option<usize>) -> Frame {
        Frame {
            index,
            time: index as f32 / 30.0,
            values: (0..v)
                .map(|i| [i as f32, index as f32 * 0.5, -(i as f32) * 0.25])
                .collect(),
            landmarks: landmarks.map(|l| (0..l).map(|i| [i as f32 + 0.5, 1.0, 2.0]).collect()),
        }
    }

    fn write_stream(header: Fc4dHeader, frames: &[Frame]) -> Vec<u8> {
        let mut writer = Fc4dWriter::new(Vec::new(), header).unwrap();
        for f in frames {
            writer.write_frame(f).unwrap();
        }
        writer.finish().unwrap()
    }

    #[test]
    fn round_trips_f32_with_landmarks() {
        let header = Fc4dHeader::new(5, Some(2), 3, 30.0, OutputKind::Displacements, false);
        let frames: Vec<Frame> = (0..3).map(|i| frame(i, 5, Some(2))).collect();
        let bytes = write_stream(header, &frames);
        assert_eq!(&bytes[..4], b"FC4D");
        assert_eq!(bytes.len(), HEADER_LEN + 3 * header.frame_record_len() + 5);
        let stream = read_stream(bytes.as_slice()).unwrap();
        assert_eq!(stream.header, header);
        assert!(stream.header.displacements() && stream.header.has_landmarks());
        assert_eq!(stream.frames, frames);
        assert_eq!(stream.frames_sent, 3);
        assert_eq!(stream.error, None);
    }

    #[test]
    fn f16_values_round_trip_within_half_precision() {
        let header = Fc4dHeader::new(4, None, 2, 24.0, OutputKind::Positions, true);
        let frames: Vec<Frame> = (0..2).map(|i| frame(i, 4, None)).collect();
        let bytes = write_stream(header, &frames);
        assert_eq!(bytes.len(), HEADER_LEN + 2 * (1 + 4 + 4 * 6) + 5);
        let stream = read_stream(bytes.as_slice()).unwrap();
        for (got, want) in stream.frames.iter().zip(&frames) {
            for (a, b) in got
                .values
                .iter()
                .flatten()
                .zip(want.values.iter().flatten())
            {
                assert!((a - b).abs() <= b.abs() * 1e-3 + 1e-3, "{a} vs {b}");
            }
        }
    }

    #[test]
    fn error_record_is_read_back() {
        let header = Fc4dHeader::new(2, None, 4, 30.0, OutputKind::Positions, false);
        let mut writer = Fc4dWriter::new(Vec::new(), header).unwrap();
        writer.write_frame(&frame(0, 2, None)).unwrap();
        writer
            .write_error(r#"{"error":{"type":"internal","message":"boom"}}"#)
            .unwrap();
        let stream = read_stream(writer.finish().unwrap().as_slice()).unwrap();
        assert_eq!(stream.frames.len(), 1);
        assert_eq!(stream.frames_sent, 1);
        assert!(stream.error.unwrap().contains("boom"));
    }

    #[test]
    fn truncation_and_bad_magic_are_typed_errors() {
        let header = Fc4dHeader::new(3, None, 2, 30.0, OutputKind::Positions, false);
        let bytes = write_stream(header, &[frame(0, 3, None), frame(1, 3, None)]);
        for cut in [
            3,
            HEADER_LEN - 1,
            HEADER_LEN + 7,
            bytes.len() - 1,
            bytes.len() - 5,
        ] {
            let err = read_stream(&bytes[..cut]).unwrap_err();
            assert!(
                matches!(err, Fc4dError::Truncated { .. }),
                "cut {cut}: {err}"
            );
        }
        let mut bad = bytes.clone();
        bad[0] = b'X';
        assert!(matches!(
            read_stream(bad.as_slice()),
            Err(Fc4dError::BadMagic(_))
        ));
        let mut trailing = bytes.clone();
        trailing.push(0);
        assert!(matches!(
            read_stream(trailing.as_slice()),
            Err(Fc4dError::TrailingData)
        ));
        let mut bad_tag = bytes;
        bad_tag[HEADER_LEN] = 9;
        assert!(matches!(
            read_stream(bad_tag.as_slice()),
            Err(Fc4dError::UnknownTag(9))
        ));
    }

    #[test]
    fn writer_refuses_out_of_order_and_wrong_sizes() {
        let header = Fc4dHeader::new(3, Some(1), 2, 30.0, OutputKind::Positions, false);
        let mut writer = Fc4dWriter::new(Vec::new(), header).unwrap();
        assert!(matches!(
            writer.write_frame(&frame(1, 3, Some(1))),
            Err(Fc4dError::FrameIndex { .. })
        ));
        assert!(matches!(
            writer.write_frame(&frame(0, 2, Some(1))),
            Err(Fc4dError::VertexCount { .. })
        ));
        assert!(matches!(
            writer.write_frame(&frame(0, 3, None)),
            Err(Fc4dError::LandmarkCount { .. })
        ));
        writer.write_frame(&frame(0, 3, Some(1))).unwrap();
        writer.write_frame(&frame(1, 3, Some(1))).unwrap();
        assert!(matches!(
            writer.write_frame(&frame(2, 3, Some(1))),
            Err(Fc4dError::TooManyFrames(2))
        ));
    }

    #[test]
    fn absurd_header_is_refused_before_allocating() {
        let mut header = Fc4dHeader::new(3, None, 2, 30.0, OutputKind::Positions, false).encode();
        header[8..12].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(
            Fc4dReader::new(header.as_slice()),
            Err(Fc4dError::HeaderRange { .. })
        ));
    }
}
