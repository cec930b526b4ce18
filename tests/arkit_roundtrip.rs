//! ARKit round trip on ICT-4D's ground truth: the test identities' sequences are made from known
//! recipe weights on transferred ICT shapes, so solving their ground-truth meshes on the
//! identity's ARKit rig must give those weights back (0.01) with a residual under 0.01 mm. The
//! recipes' two-sided shapes that ARKit has one shape for (`browInnerUp`, `cheekPuff`) are named,
//! and their residual is bounded by the fit at the mean of the two sides.

mod common;

use fc4dfs::arkit::{ARKIT_NAMES, ArkitBasis, DEFAULT_CACHE_CAPACITY};
use fc4dfs::bundle::arkit_basis::ArkitBasisFile;
use fc4dfs::data::dataset::{Dataset, Split};
use fc4dfs::data::synth::{SynthOptions, synthesize};
use fc4dfs::face_model::{FaceModel, Region};
use std::collections::BTreeMap;

#[test]
fn ground_truth_weights_come_back() {
    let Some(path) = common::face_model_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut opts = SynthOptions::new(path.clone(), dir.path().join("ict4d"));
    opts.identities = 4;
    opts.seed = 11;
    synthesize(&opts, &|_, _| {}).unwrap();
    let dataset = Dataset::open(&dir.path().join("ict4d")).unwrap();
    let model = FaceModel::load(&path, Region::Narrow).unwrap();
    let file = ArkitBasisFile::from_model(&model);
    let basis = ArkitBasis::new(
        &model.neutral,
        &file.names,
        &file.shapes,
        &model.neutral.vertices,
        "cm",
        DEFAULT_CACHE_CAPACITY,
    )
    .unwrap();
    // ICT name -> (ARKit index, sides of that ARKit shape)
    let mut of_ict: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
    for (j, src) in basis.sources().iter().enumerate() {
        for &i in src {
            of_ict.insert(file.names[i].as_str(), (j, src.len()));
        }
    }
    let test = dataset.split(Split::Test);
    assert!(!test.is_empty());
    let (mut worst_w, mut worst_r, mut frames, mut two_sided) = (0f32, 0f32, 0usize, 0usize);
    let mut two_sided_names = std::collections::BTreeSet::new();
    let mut rigs = BTreeMap::new();
    for &seq in &test {
        let info = &dataset.sequences()[seq];
        let neutral = dataset.neutral(info.identity).unwrap();
        let rig = rigs
            .entry(info.identity)
            .or_insert_with(|| basis.rig_for(&neutral).unwrap())
            .clone();
        let motion = dataset.motion(seq).unwrap();
        for k in 0..=8 {
            let t = k as f32 / 8.0;
            let mesh = dataset.mesh_at(seq, t).unwrap();
            let d: Vec<[f32; 3]> = mesh
                .iter()
                .zip(&neutral)
                .map(|(m, n)| std::array::from_fn(|c| m[c] - n[c]))
                .collect();
            let fit = rig.solve(&d, None).unwrap();
            // expected ARKit weights, and the two sides of the two-sided ones
            let mut expected = vec![0f32; 52];
            let mut sides: BTreeMap<usize, Vec<f32>> = BTreeMap::new();
            for (track, w) in motion.tracks.iter().zip(motion.track_weights(t)) {
                let Some(&(j, n_sides)) = of_ict.get(track.name.as_str()) else {
                    panic!("recipe shape {} has no ARKit shape", track.name);
                };
                if n_sides == 2 {
                    sides.entry(j).or_default().push(w);
                } else {
                    expected[j] = w;
                }
            }
            let asymmetric: Vec<(usize, f32, f32)> = sides
                .iter()
                .map(|(&j, ws)| {
                    let (l, r) = (ws[0], *ws.get(1).unwrap_or(&0.0));
                    (j, l, r)
                })
                .filter(|&(_, l, r)| (l - r).abs() > 1e-6)
                .collect();
            for (&j, ws) in &sides {
                expected[j] = ws.iter().sum::<f32>() / 2.0;
            }
            frames += 1;
            if asymmetric.is_empty() {
                for j in 0..52 {
                    let err = (fit.weights[j] - expected[j]).abs();
                    assert!(
                        err < 0.01,
                        "seq {seq} t {t} {}: {} vs {}",
                        ARKIT_NAMES[j],
                        fit.weights[j],
                        expected[j]
                    );
                    worst_w = worst_w.max(err);
                }
                assert!(
                    fit.residual_mm < 0.01,
                    "seq {seq} t {t}: residual {} mm",
                    fit.residual_mm
                );
                worst_r = worst_r.max(fit.residual_mm);
            } else {
                // ARKit's one shape for ICT's two sides: the fit can be no worse than the mean of
                // the sides (a feasible point), whose residual is half the side difference times
                // the two sides' shape difference.
                two_sided += 1;
                for &(j, _, _) in &asymmetric {
                    two_sided_names.insert(ARKIT_NAMES[j]);
                }
                // `expected` holds the mean of the two sides for the two-sided shapes
                let bound = residual_mm_of(&rig, &expected, &d);
                assert!(
                    fit.residual_mm <= bound + 0.01,
                    "seq {seq} t {t}: residual {} mm over the mean-of-sides bound {bound}",
                    fit.residual_mm
                );
                for j in (0..52).filter(|j| !asymmetric.iter().any(|a| a.0 == *j)) {
                    // other shapes may move a little to absorb the side difference
                    assert!(
                        (fit.weights[j] - expected[j]).abs() < 0.1,
                        "seq {seq} {}",
                        ARKIT_NAMES[j]
                    );
                }
            }
        }
    }
    eprintln!(
        "ARKit round trip: {frames} ground-truth frames of {} test sequences; symmetric frames: \
         worst weight error {worst_w:.2e}, worst residual {worst_r:.2e} mm; {two_sided} frames with \
         two-sided shapes {two_sided_names:?} bounded by their mean-of-sides fit",
        test.len()
    );
    assert!(
        frames > two_sided,
        "every frame was asymmetric: nothing was checked exactly"
    );
}

/// RMS over the vertices of `|B w - d|`, in mm (cm model).
fn residual_mm_of(rig: &fc4dfs::arkit::ArkitRig, w: &[f32], d: &[[f32; 3]]) -> f32 {
    let fit = rig.displacement(w);
    let sq: f64 = fit
        .iter()
        .zip(d)
        .map(|(a, b)| (0..3).map(|c| f64::from(a[c] - b[c]).powi(2)).sum::<f64>())
        .sum();
    ((sq / d.len() as f64).sqrt() * 10.0) as f32
}
