//! DEMO ONLY: a synthetic [`Generator`] (a face-sized curved grid with a smooth, label-dependent
//! bulge) so the server can be tried and tested end to end without a trained bundle
//! (`fc4dfs serve --demo`). It is not a model and says so in its name.

use crate::core::{
    Frame, GenerateError, GenerateParams, Generator, ModelInfo, OutputKind, Profile,
};
use crate::mesh::Mesh;
use std::ops::ControlFlow;
use std::time::Duration;

/// Labels the demo answers to.
pub const DEMO_LABELS: [&str; 5] = ["high_smile", "mouth_open", "eyebrow", "happy", "surprise"];
/// Frames per simulated decode call (recorded as the decode batch size).
const DEMO_DECODE_BATCH: usize = 8;

/// The synthetic demo generator.
pub struct DemoGenerator {
    info: ModelInfo,
    template: Mesh,
    landmark_ids: Vec<usize>,
    frame_delay: Duration,
}

impl DemoGenerator {
    /// A `grid` x `grid` vertex face-sized patch (cm); `frame_delay` is slept before each frame.
    pub fn new(grid: usize, frame_delay: Duration) -> Self {
        let grid = grid.max(3);
        let template = curved_grid(grid);
        let vertex_count = template.vertices.len();
        let landmark_count = 68.min(vertex_count);
        let landmark_ids = (0..landmark_count)
            .map(|k| k * vertex_count / landmark_count)
            .collect();
        let info = ModelInfo {
            name: "demo (synthetic; not a trained model)".into(),
            labels: DEMO_LABELS.iter().map(|s| s.to_string()).collect(),
            profiles: Profile::ALL
                .iter()
                .map(|p| p.as_str().to_string())
                .collect(),
            units: "cm".into(),
            vertex_count,
            landmark_count,
            fps_min: 1.0,
            fps_max: 240.0,
            max_frames: 1000,
        };
        Self {
            info,
            template,
            landmark_ids,
            frame_delay,
        }
    }

    fn label_index(&self, label: &str) -> Option<usize> {
        self.info.labels.iter().position(|l| l == label)
    }

    fn displacement(&self, label: usize, p: [f32; 3], weight: f32) -> [f32; 3] {
        let k = label as f32 + 1.0;
        let bump =
            (0.35 * k * p[0] + 0.2 * p[1]).sin() * (-(p[0] * p[0] + p[1] * p[1]) / 60.0).exp();
        [
            0.05 * weight * bump,
            0.1 * weight * bump,
            0.6 * weight * bump,
        ]
    }
}

/// Profile weight at normalised time `t`: `return` rises and falls, `hold` rises and stays.
fn profile_weight(profile: Profile, t: f32) -> f32 {
    match profile {
        Profile::Return => (std::f32::consts::PI * t).sin(),
        Profile::Hold => t * t * (3.0 - 2.0 * t),
    }
}

fn curved_grid(n: usize) -> Mesh {
    let mut vertices = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            let u = i as f32 / (n - 1) as f32 * 2.0 - 1.0;
            let v = j as f32 / (n - 1) as f32 * 2.0 - 1.0;
            vertices.push([7.0 * u, 9.0 * v, 4.0 * (1.0 - 0.5 * (u * u + v * v))]);
        }
    }
    let mut faces = Vec::with_capacity(2 * (n - 1) * (n - 1));
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let a = (j * n + i) as u32;
            let (b, c, d) = (a + 1, a + n as u32, a + n as u32 + 1);
            faces.push([a, b, d]);
            faces.push([a, d, c]);
        }
    }
    Mesh::new(vertices, faces)
}

impl Generator for DemoGenerator {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn template(&self) -> &Mesh {
        &self.template
    }

    fn generate(
        &self,
        params: &GenerateParams,
        sink: &mut dyn FnMut(Frame) -> ControlFlow<()>,
    ) -> Result<usize, GenerateError> {
        self.validate(params)?;
        let label = self.label_index(&params.label).unwrap_or(0);
        let neutral = params.neutral.as_deref().unwrap_or(&self.template.vertices);
        for index in 0..params.frames {
            if index % DEMO_DECODE_BATCH == 0 {
                let batch = DEMO_DECODE_BATCH.min(params.frames - index);
                crate::core::report_decode_batch(batch);
            }
            if !self.frame_delay.is_zero() {
                std::thread::sleep(self.frame_delay);
            }
            let t = index as f32 / (params.frames - 1) as f32;
            let weight = params.intensity * profile_weight(params.profile, t);
            let displacements: Vec<[f32; 3]> = neutral
                .iter()
                .map(|p| self.displacement(label, *p, weight))
                .collect();
            let positions: Vec<[f32; 3]> = neutral
                .iter()
                .zip(&displacements)
                .map(|(p, d)| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
                .collect();
            let landmarks = params
                .include_landmarks
                .then(|| self.landmark_ids.iter().map(|&i| positions[i]).collect());
            let values = match params.output {
                OutputKind::Positions => positions,
                OutputKind::Displacements => displacements,
            };
            let frame = Frame {
                index,
                time: index as f32 / params.fps,
                values,
                landmarks,
            };
            if sink(frame).is_break() {
                return Ok(index + 1);
            }
        }
        Ok(params.frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_zero_is_the_neutral_and_return_comes_back() {
        let demo = DemoGenerator::new(6, Duration::ZERO);
        let params = GenerateParams {
            label: "happy".into(),
            profile: Profile::Return,
            frames: 5,
            fps: 30.0,
            neutral: None,
            intensity: 1.0,
            output: OutputKind::Positions,
            include_landmarks: true,
        };
        let mut frames = Vec::new();
        assert_eq!(
            demo.generate(&params, &mut |f| {
                frames.push(f);
                ControlFlow::Continue(())
            })
            .unwrap(),
            5
        );
        assert_eq!(frames[0].values, demo.template().vertices);
        assert_ne!(frames[2].values, demo.template().vertices);
        let last_error: f32 = frames[4]
            .values
            .iter()
            .zip(&demo.template().vertices)
            .map(|(a, b)| (a[2] - b[2]).abs())
            .sum();
        assert!(
            last_error < 1e-3,
            "return profile ends near the neutral: {last_error}"
        );
        assert_eq!(frames[1].landmarks.as_ref().unwrap().len(), 36);
        let mut count = 0;
        assert_eq!(
            demo.generate(&params, &mut |_| {
                count += 1;
                if count == 2 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            })
            .unwrap(),
            2
        );
    }
}
