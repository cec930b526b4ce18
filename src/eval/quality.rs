//! Surface and motion quality of generated mesh sequences against the ground truth: noise ratio, extra flipped triangles, lip-vertex error and jerk ratio (`docs/metrics.md`).
//!
//! Per sequence (frame 0 is the shared neutral):
//! - noise ratio: `r(D_gen) / r(D_gt)` at the apex frame (the ground-truth frame that moves
//!   most), `r(D) = |L D| / |D|` with the template's uniform Laplacian;
//! - extra flipped triangles: the worst frame's share of triangles whose normal points
//!   against the neutral's, generated minus ground truth, in percentage points;
//! - extra tangled triangles: the same for triangles whose normal points against the surface
//!   around them (a local fold; a crease that turns over as a whole is flipped, not tangled);
//! - LVE: the largest error over the lip vertices of a frame, averaged over the frames (mm);
//! - jerk: `|x_{t+1} - 2 x_t + x_{t-1}|` summed over vertices and frames, pooled over
//!   sequences, generated over ground truth.
//!
//! Noise ratios, extra flips and extra tangles are averaged per label; a summary gives the median and the
//! worst label.

use std::collections::BTreeMap;

use serde::Serialize;

use super::metrics::MeanStd;
use crate::mesh::laplacian::{
    UniformLaplacian, edge_neighbour_faces, flipped_share, tangled_faces, tangled_share,
};

/// First and last landmark of the lips in the 68-point scheme (48..=67).
const LIP_LANDMARKS: std::ops::RangeInclusive<usize> = 48..=67;
/// Mouth corners (the mouth width sets the lip region's radius).
const MOUTH_CORNERS: (usize, usize) = (48, 54);
/// A vertex is a lip vertex within this share of the mouth width of a lip landmark.
const LIP_RADIUS_OF_MOUTH_WIDTH: f32 = 0.2;

/// What the quality measures need of the template: its Laplacian, faces and lip region.
#[derive(Debug, Clone)]
pub struct QualityContext {
    laplacian: UniformLaplacian,
    faces: Vec<[u32; 3]>,
    face_neighbours: Vec<Vec<u32>>,
    lip_vertices: Vec<u32>,
}

/// One sequence's measures.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SequenceQuality {
    /// `None` when the ground truth does not move.
    pub noise_ratio: Option<f64>,
    pub extra_flips_pp: f64,
    pub extra_tangles_pp: f64,
    pub lve_mm: f64,
    /// Summed jerk norms (mm) and the count of terms, generated and ground truth.
    pub jerk_gen: f64,
    pub jerk_gt: f64,
    pub jerk_terms: usize,
}

impl QualityContext {
    /// From the template's vertices, faces and 68 landmark vertex ids (the lip region is the
    /// vertices within 0.2 mouth widths of a lip landmark; with fewer than 68 landmarks, none).
    pub fn new(template: &[[f32; 3]], faces: &[[u32; 3]], landmark_ids: &[u32]) -> Self {
        Self {
            laplacian: UniformLaplacian::new(template.len(), faces),
            faces: faces.to_vec(),
            face_neighbours: edge_neighbour_faces(faces),
            lip_vertices: lip_vertices(template, landmark_ids),
        }
    }

    pub fn lip_vertices(&self) -> &[u32] {
        &self.lip_vertices
    }

    /// The measures of one generated sequence against its ground truth (same frame count and
    /// vertex order; frame 0 the neutral). `mm` converts the mesh units to millimetres.
    pub fn sequence(
        &self,
        generated: &[Vec<[f32; 3]>],
        truth: &[Vec<[f32; 3]>],
        mm: f32,
    ) -> SequenceQuality {
        let n = generated.len().min(truth.len());
        let Some(neutral) = truth.first() else {
            return SequenceQuality::default();
        };
        let disp = |m: &[[f32; 3]]| -> Vec<[f32; 3]> {
            m.iter()
                .zip(neutral)
                .map(|(p, q)| [p[0] - q[0], p[1] - q[1], p[2] - q[2]])
                .collect()
        };
        let moved: Vec<f64> = (0..n).map(|t| norm2(&disp(&truth[t]))).collect();
        let apex = (1..n).max_by(|&a, &b| moved[a].total_cmp(&moved[b]));
        let noise_ratio = apex.and_then(|t| {
            let gt = self.laplacian.noise(&disp(&truth[t]))?;
            let generated_r = self.laplacian.noise(&disp(&generated[t]))?;
            (gt > 0.0).then_some(generated_r / gt)
        });
        let worst = |frames: &[Vec<[f32; 3]>]| {
            frames[1..n]
                .iter()
                .map(|m| flipped_share(&self.faces, neutral, m))
                .fold(0f64, f64::max)
        };
        let neutral_tangles = tangled_faces(&self.faces, &self.face_neighbours, neutral);
        let worst_tangled = |frames: &[Vec<[f32; 3]>]| {
            frames[1..n]
                .iter()
                .map(|m| tangled_share(&neutral_tangles, &self.faces, &self.face_neighbours, m))
                .fold(0f64, f64::max)
        };
        let (extra_flips_pp, extra_tangles_pp) = if n > 1 {
            (
                100.0 * (worst(generated) - worst(truth)),
                100.0 * (worst_tangled(generated) - worst_tangled(truth)),
            )
        } else {
            (0.0, 0.0)
        };
        let mut lve = MeanStd::default();
        for t in 1..n {
            let worst_lip = self
                .lip_vertices
                .iter()
                .map(|&v| distance(&generated[t][v as usize], &truth[t][v as usize]))
                .fold(0f32, f32::max);
            lve.push(f64::from(worst_lip * mm));
        }
        let (mut jerk_gen, mut jerk_gt, mut jerk_terms) = (0f64, 0f64, 0usize);
        for t in 1..n.saturating_sub(1) {
            jerk_gen +=
                jerk_sum(&generated[t - 1], &generated[t], &generated[t + 1]) * f64::from(mm);
            jerk_gt += jerk_sum(&truth[t - 1], &truth[t], &truth[t + 1]) * f64::from(mm);
            jerk_terms += neutral.len();
        }
        SequenceQuality {
            noise_ratio,
            extra_flips_pp,
            extra_tangles_pp,
            lve_mm: lve.mean(),
            jerk_gen,
            jerk_gt,
            jerk_terms,
        }
    }
}

fn norm2(d: &[[f32; 3]]) -> f64 {
    d.iter()
        .flat_map(|p| p.iter())
        .map(|&x| f64::from(x) * f64::from(x))
        .sum()
}

fn distance(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn jerk_sum(a: &[[f32; 3]], b: &[[f32; 3]], c: &[[f32; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .zip(c)
        .map(|((p, q), r)| {
            let j = [0, 1, 2].map(|k| f64::from(r[k]) - 2.0 * f64::from(q[k]) + f64::from(p[k]));
            (j[0] * j[0] + j[1] * j[1] + j[2] * j[2]).sqrt()
        })
        .sum()
}

/// The template vertices within [`LIP_RADIUS_OF_MOUTH_WIDTH`] mouth widths of a lip landmark.
fn lip_vertices(template: &[[f32; 3]], landmark_ids: &[u32]) -> Vec<u32> {
    if landmark_ids.len() < 68 {
        return Vec::new();
    }
    let at = |i: usize| template.get(landmark_ids[i] as usize).copied();
    let (Some(a), Some(b)) = (at(MOUTH_CORNERS.0), at(MOUTH_CORNERS.1)) else {
        return Vec::new();
    };
    let radius = LIP_RADIUS_OF_MOUTH_WIDTH * distance(&a, &b);
    let lips: Vec<[f32; 3]> = LIP_LANDMARKS.filter_map(at).collect();
    template
        .iter()
        .enumerate()
        .filter(|(_, p)| lips.iter().any(|l| distance(p, l) <= radius))
        .map(|(v, _)| v as u32)
        .collect()
}

#[derive(Debug, Clone, Default)]
struct LabelAcc {
    noise: MeanStd,
    flips: MeanStd,
    tangles: MeanStd,
}

/// Running quality figures of one table row.
#[derive(Debug, Clone, Default)]
pub struct QualityAcc {
    labels: BTreeMap<usize, LabelAcc>,
    lve: MeanStd,
    jerk_gen: f64,
    jerk_gt: f64,
    jerk_terms: usize,
    sequences: usize,
}

/// One label's averages.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LabelQuality {
    pub label: String,
    pub noise_ratio: Option<f64>,
    pub extra_flips_pp: f64,
    pub extra_tangles_pp: f64,
    pub sequences: u64,
}

/// A row's quality figures.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct QualitySummary {
    pub noise_ratio_median: Option<f64>,
    pub noise_ratio_max: Option<f64>,
    pub noise_ratio_max_label: Option<String>,
    pub extra_flips_pp_max: Option<f64>,
    pub extra_flips_max_label: Option<String>,
    pub extra_tangles_pp_max: Option<f64>,
    pub extra_tangles_max_label: Option<String>,
    pub lve_mm: Option<f64>,
    pub jerk_ratio: Option<f64>,
    pub per_label: Vec<LabelQuality>,
}

impl QualityAcc {
    pub fn push(&mut self, label: usize, q: &SequenceQuality) {
        let acc = self.labels.entry(label).or_default();
        if let Some(r) = q.noise_ratio {
            acc.noise.push(r);
        }
        acc.flips.push(q.extra_flips_pp);
        acc.tangles.push(q.extra_tangles_pp);
        self.lve.push(q.lve_mm);
        self.jerk_gen += q.jerk_gen;
        self.jerk_gt += q.jerk_gt;
        self.jerk_terms += q.jerk_terms;
        self.sequences += 1;
    }

    pub fn merge(&mut self, other: &QualityAcc) {
        for (label, acc) in &other.labels {
            let mine = self.labels.entry(*label).or_default();
            mine.noise.merge(&acc.noise);
            mine.flips.merge(&acc.flips);
            mine.tangles.merge(&acc.tangles);
        }
        self.lve.merge(&other.lve);
        self.jerk_gen += other.jerk_gen;
        self.jerk_gt += other.jerk_gt;
        self.jerk_terms += other.jerk_terms;
        self.sequences += other.sequences;
    }

    pub fn sequences(&self) -> usize {
        self.sequences
    }

    /// The summary, naming labels by `names` (index -> name).
    pub fn summary(&self, names: &[String]) -> QualitySummary {
        let name = |i: usize| names.get(i).cloned().unwrap_or_else(|| i.to_string());
        let per_label: Vec<LabelQuality> = self
            .labels
            .iter()
            .map(|(&l, a)| LabelQuality {
                label: name(l),
                noise_ratio: (a.noise.count() > 0).then(|| a.noise.mean()),
                extra_flips_pp: a.flips.mean(),
                extra_tangles_pp: a.tangles.mean(),
                sequences: a.flips.count(),
            })
            .collect();
        let mut noise: Vec<(f64, &str)> = per_label
            .iter()
            .filter_map(|l| l.noise_ratio.map(|r| (r, l.label.as_str())))
            .collect();
        noise.sort_by(|a, b| a.0.total_cmp(&b.0));
        let flips_max = per_label
            .iter()
            .max_by(|a, b| a.extra_flips_pp.total_cmp(&b.extra_flips_pp));
        let tangles_max = per_label
            .iter()
            .max_by(|a, b| a.extra_tangles_pp.total_cmp(&b.extra_tangles_pp));
        QualitySummary {
            noise_ratio_median: median(&noise.iter().map(|x| x.0).collect::<Vec<_>>()),
            noise_ratio_max: noise.last().map(|x| x.0),
            noise_ratio_max_label: noise.last().map(|x| x.1.to_string()),
            extra_flips_pp_max: flips_max.map(|l| l.extra_flips_pp),
            extra_flips_max_label: flips_max.map(|l| l.label.clone()),
            extra_tangles_pp_max: tangles_max.map(|l| l.extra_tangles_pp),
            extra_tangles_max_label: tangles_max.map(|l| l.label.clone()),
            lve_mm: (self.lve.count() > 0).then(|| self.lve.mean()),
            jerk_ratio: (self.jerk_gt > 0.0).then(|| self.jerk_gen / self.jerk_gt),
            per_label,
        }
    }
}

/// The median of sorted values (the mean of the middle two for an even count).
fn median(sorted: &[f64]) -> Option<f64> {
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some(0.5 * (sorted[n / 2 - 1] + sorted[n / 2])),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::mesh::test_grid as grid;

    /// A sequence of `frames` frames moving `neutral` along the smooth field `d` with weights `w(t)`.
    fn moving(neutral: &[[f32; 3]], d: &[[f32; 3]], w: &[f32]) -> Vec<Vec<[f32; 3]>> {
        w.iter()
            .map(|&s| {
                neutral
                    .iter()
                    .zip(d)
                    .map(|(p, q)| [p[0] + s * q[0], p[1] + s * q[1], p[2] + s * q[2]])
                    .collect()
            })
            .collect()
    }

    fn bump(v: &[[f32; 3]]) -> Vec<[f32; 3]> {
        v.iter()
            .map(|p| {
                [
                    0.0,
                    0.0,
                    0.05 * (p[0] * 0.7).sin() * (p[1] * 0.5).cos() + 0.1,
                ]
            })
            .collect()
    }

    #[test]
    fn a_sequence_against_itself_is_perfect() {
        let (v, f) = grid(8);
        let ctx = QualityContext::new(&v, &f, &[]);
        let seq = moving(&v, &bump(&v), &[0.0, 0.3, 0.8, 1.0, 0.6]);
        let q = ctx.sequence(&seq, &seq, 10.0);
        assert_eq!(q.noise_ratio, Some(1.0));
        assert_eq!(q.extra_flips_pp, 0.0);
        assert_eq!(q.extra_tangles_pp, 0.0);
        assert_eq!(q.lve_mm, 0.0);
        assert!((q.jerk_gen / q.jerk_gt - 1.0).abs() < 1e-12);
    }

    #[test]
    fn noise_on_the_apex_raises_the_ratio_and_flips_are_counted() {
        let (v, f) = grid(8);
        let ctx = QualityContext::new(&v, &f, &[]);
        let truth = moving(&v, &bump(&v), &[0.0, 0.5, 1.0, 0.5]);
        let mut noisy = truth.clone();
        for (k, p) in noisy[2].iter_mut().enumerate() {
            p[2] += if k % 2 == 0 { 0.02 } else { -0.02 };
        }
        let q = ctx.sequence(&noisy, &truth, 1.0);
        assert!(q.noise_ratio.expect("moves") > 1.5, "{q:?}");
        // one triangle of 98 flipped in frame 1: vertex 0 pushed across the edge 1-9
        let mut flipped = truth.clone();
        flipped[1][0] = [1.5, 0.0, flipped[1][0][2]];
        let q = ctx.sequence(&flipped, &truth, 1.0);
        assert!(
            (q.extra_flips_pp - 100.0 / f.len() as f64).abs() < 1e-9,
            "{q:?}"
        );
        // ... and folded against its neighbours: a tangle (its neighbour across the diagonal
        // sits between a folded and an unfolded face, so it may count too)
        let one = 100.0 / f.len() as f64;
        assert!(
            q.extra_tangles_pp > one - 1e-9 && q.extra_tangles_pp < 2.0 * one + 1e-9,
            "{q:?}"
        );
        // the whole surface turned over in frame 2 (mirrored): flips, no tangle
        let mut turned = truth.clone();
        turned[2] = truth[2].iter().map(|p| [-p[0], p[1], p[2]]).collect();
        let q = ctx.sequence(&turned, &truth, 1.0);
        assert!((q.extra_flips_pp - 100.0).abs() < 1e-9, "{q:?}");
        assert_eq!(q.extra_tangles_pp, 0.0, "{q:?}");
    }

    #[test]
    fn lve_is_the_worst_lip_vertex_and_jerk_doubles_with_doubled_acceleration() {
        let (v, f) = grid(4);
        let mut ctx = QualityContext::new(&v, &f, &[]);
        ctx.lip_vertices = vec![5, 6];
        let truth = moving(&v, &vec![[0.0, 0.0, 1.0]; v.len()], &[0.0, 1.0, 0.0]);
        let mut out = truth.clone();
        out[1][6][2] += 0.3;
        out[1][0][2] += 0.9; // not a lip vertex
        let q = ctx.sequence(&out, &truth, 10.0);
        assert!((q.lve_mm - 0.3 * 10.0 / 2.0).abs() < 1e-5, "{q:?}"); // frames 1 and 2, 3 mm and 0
        let twice = moving(&v, &vec![[0.0, 0.0, 2.0]; v.len()], &[0.0, 1.0, 0.0]);
        let q = ctx.sequence(&twice, &truth, 1.0);
        assert!((q.jerk_gen / q.jerk_gt - 2.0).abs() < 1e-9);
    }

    #[test]
    fn the_summary_takes_the_median_and_the_worst_label() {
        let mut acc = QualityAcc::default();
        for (label, r, flips) in [(0, 1.0, 0.0), (1, 1.2, 0.1), (2, 3.0, -0.2), (2, 1.0, 0.0)] {
            let q = SequenceQuality {
                noise_ratio: Some(r),
                extra_flips_pp: flips,
                extra_tangles_pp: -flips,
                ..SequenceQuality::default()
            };
            acc.push(label, &q);
        }
        let names: Vec<String> = ["a", "b", "c"].map(String::from).to_vec();
        let s = acc.summary(&names);
        assert_eq!(s.noise_ratio_median, Some(1.2));
        assert_eq!(s.noise_ratio_max, Some(2.0));
        assert_eq!(s.noise_ratio_max_label.as_deref(), Some("c"));
        assert_eq!(s.extra_flips_pp_max, Some(0.1));
        assert_eq!(s.extra_flips_max_label.as_deref(), Some("b"));
        assert_eq!(s.extra_tangles_pp_max, Some(0.1));
        assert_eq!(s.extra_tangles_max_label.as_deref(), Some("c"));
        assert_eq!(median(&[1.0, 2.0, 4.0, 8.0]), Some(3.0));
    }

    #[test]
    fn lip_vertices_surround_the_lip_landmarks() {
        let (v, f) = grid(20);
        // 68 landmarks: lips (48..=67) around vertex (10,10), corners 4 apart, others far
        let mut ids = vec![0u32; 68];
        for (k, id) in ids.iter_mut().enumerate().skip(48) {
            *id = (10 * 20 + 8 + (k % 5)) as u32;
        }
        ids[48] = 10 * 20 + 8;
        ids[54] = 10 * 20 + 12;
        let ctx = QualityContext::new(&v, &f, &ids);
        // radius 0.2 * 4 = 0.8: exactly the landmark vertices (grid spacing 1)
        let mut lips = ctx.lip_vertices().to_vec();
        lips.sort_unstable();
        assert_eq!(lips, (208..=212).collect::<Vec<u32>>());
    }
}
