//! A sequence as a folder of Wavefront OBJ files, `frame_0000.obj`, `frame_0001.obj`, ...
//! written with the mesh module's OBJ writer.

use super::ExportError;
use crate::core::{Frame, OutputKind};
use crate::mesh::Mesh;
use crate::mesh::obj::obj_string;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The file name of frame `index`.
pub fn frame_file_name(index: usize) -> String {
    format!("frame_{index:04}.obj")
}

/// Write every frame as an OBJ file under `dir` (created if missing); displacements are added to
/// `neutral` first. Returns the written paths in frame order.
pub fn write_obj_dir(
    dir: &Path,
    neutral: &[[f32; 3]],
    faces: &[[u32; 3]],
    frames: &[Frame],
    output: OutputKind,
) -> Result<Vec<PathBuf>, ExportError> {
    std::fs::create_dir_all(dir)?;
    frames
        .iter()
        .map(|frame| {
            if frame.values.len() != neutral.len() {
                return Err(ExportError::Invalid(format!(
                    "frame {} has {} values, expected {}",
                    frame.index,
                    frame.values.len(),
                    neutral.len()
                )));
            }
            let mesh = Mesh::new(frame_positions(neutral, frame, output), faces.to_vec());
            let text = obj_string(&mesh)
                .map_err(|e| ExportError::Invalid(format!("frame {}: {e}", frame.index)))?;
            let path = dir.join(frame_file_name(frame.index));
            let mut file = std::io::BufWriter::new(std::fs::File::create(&path)?);
            file.write_all(text.as_bytes())?;
            file.flush()?;
            Ok(path)
        })
        .collect()
}

fn frame_positions(neutral: &[[f32; 3]], frame: &Frame, output: OutputKind) -> Vec<[f32; 3]> {
    match output {
        OutputKind::Positions => frame.values.clone(),
        OutputKind::Displacements => frame
            .values
            .iter()
            .zip(neutral)
            .map(|(d, n)| [n[0] + d[0], n[1] + d[1], n[2] + d[2]])
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_one_obj_per_frame_with_positions() {
        let dir = tempfile::tempdir().unwrap();
        let neutral = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.5, 0.0]];
        let faces = vec![[0, 1, 2]];
        let frames: Vec<Frame> = (0..2)
            .map(|i| Frame {
                index: i,
                time: 0.0,
                values: vec![[0.0, 0.0, i as f32]; 3],
                landmarks: None,
            })
            .collect();
        let paths = write_obj_dir(
            dir.path(),
            &neutral,
            &faces,
            &frames,
            OutputKind::Displacements,
        )
        .unwrap();
        assert_eq!(
            paths
                .iter()
                .map(|p| p.file_name().unwrap().to_str().unwrap())
                .collect::<Vec<_>>(),
            ["frame_0000.obj", "frame_0001.obj"]
        );
        let back = crate::mesh::obj::read_obj(&paths[1]).unwrap();
        assert_eq!(
            back.vertices,
            vec![[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.5, 1.0]]
        );
        assert_eq!(back.faces, faces);
    }
}
