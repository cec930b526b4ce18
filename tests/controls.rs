//! The controls of DESIGN section 10 on the shipped bundle: seeded variety is reproducible and
//! varied, a requested apex moves the peak, asymmetry weakens the requested side, a label mix
//! lies between its labels, and every bad control is refused naming its field.

use fc4dfs::core::{
    ControlParams, GenerateError, GenerateParams, Generator, OutputKind, Profile, Timing,
};
use fc4dfs::pipeline::BundleGenerator;
use std::path::Path;
use std::sync::OnceLock;

fn generator() -> &'static BundleGenerator {
    static GEN: OnceLock<BundleGenerator> = OnceLock::new();
    GEN.get_or_init(|| BundleGenerator::load(Path::new("models/default")).unwrap())
}

fn params(label: &str, frames: usize, controls: ControlParams) -> GenerateParams {
    GenerateParams {
        label: label.into(),
        profile: Profile::Return,
        frames,
        fps: 30.0,
        neutral: None,
        intensity: 1.0,
        output: OutputKind::Displacements,
        include_landmarks: true,
        controls,
    }
}

/// Per frame, the landmarks' displacements from frame 0.
fn landmark_tracks(p: &GenerateParams) -> Vec<Vec<[f32; 3]>> {
    let frames = generator().generate_all(p).unwrap();
    let lm0 = frames[0].landmarks.clone().unwrap();
    frames
        .iter()
        .map(|f| {
            let lm = f.landmarks.as_ref().unwrap();
            lm.iter()
                .zip(&lm0)
                .map(|(a, b)| [a[0] - b[0], a[1] - b[1], a[2] - b[2]])
                .collect()
        })
        .collect()
}

fn norm(v: &[f32; 3]) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Mean landmark displacement per frame.
fn magnitude(track: &[Vec<[f32; 3]>]) -> Vec<f32> {
    track
        .iter()
        .map(|f| f.iter().map(norm).sum::<f32>() / f.len() as f32)
        .collect()
}

fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .fold((0, f32::MIN), |b, (i, &x)| if x > b.1 { (i, x) } else { b })
        .0
}

/// Mean distance between two landmark tracks.
fn track_distance(a: &[Vec<[f32; 3]>], b: &[Vec<[f32; 3]>]) -> f32 {
    let (mut sum, mut n) = (0.0, 0);
    for (fa, fb) in a.iter().zip(b) {
        for (pa, pb) in fa.iter().zip(fb) {
            sum += norm(&[pa[0] - pb[0], pa[1] - pb[1], pa[2] - pb[2]]);
            n += 1;
        }
    }
    sum / n as f32
}

fn seeded(seed: u64) -> ControlParams {
    ControlParams {
        seed: Some(seed),
        ..ControlParams::default()
    }
}

#[test]
fn the_shipped_generator_takes_controls() {
    let info = generator().info();
    let c = info
        .controls
        .as_ref()
        .expect("the default bundle's generator takes controls");
    assert_eq!(c.profiles.len(), 2);
    for p in &c.profiles {
        assert!(
            p.min.timing.onset <= p.mean.timing.onset && p.mean.timing.onset <= p.max.timing.onset
        );
        let t = p.mean.timing;
        assert!((t.onset + t.apex + t.offset - 1.0).abs() < 1e-3, "{t:?}");
    }
}

#[test]
fn the_same_seed_gives_the_same_frames_and_seeds_vary_the_timing() {
    let g = generator();
    let a = g
        .generate_all(&params("high_smile", 30, seeded(11)))
        .unwrap();
    let b = g
        .generate_all(&params("high_smile", 30, seeded(11)))
        .unwrap();
    assert_eq!(a, b, "same seed, same frames, bit for bit");
    let peaks: Vec<usize> = (0..8)
        .map(|s| {
            argmax(&magnitude(&landmark_tracks(&params(
                "high_smile",
                30,
                seeded(s),
            ))))
        })
        .collect();
    let mut distinct = peaks.clone();
    distinct.sort_unstable();
    distinct.dedup();
    assert!(distinct.len() >= 3, "8 seeds peak at only {peaks:?}");
    let unseeded = g
        .generate_all(&params("high_smile", 30, ControlParams::default()))
        .unwrap();
    assert_ne!(a, unseeded, "a seed changes the performance");
}

#[test]
fn a_requested_apex_moves_the_peak_to_it() {
    for frames in [30, 90] {
        // a short apex (0.1 of the sequence), so that the peak is one frame and not a plateau
        for timing in [
            Timing {
                onset: 0.3,
                apex: 0.1,
                offset: 0.6,
            },
            Timing {
                onset: 0.4,
                apex: 0.1,
                offset: 0.5,
            },
            Timing {
                onset: 0.6,
                apex: 0.1,
                offset: 0.3,
            },
        ] {
            let c = ControlParams {
                timing: Some(timing),
                ..ControlParams::default()
            };
            let peak = argmax(&magnitude(&landmark_tracks(&params(
                "high_smile",
                frames,
                c,
            ))));
            let want = timing.apex_centre() * (frames - 1) as f32;
            assert!(
                (peak as f32 - want).abs() <= 1.0,
                "{frames} frames, {timing:?}: peak at frame {peak}, asked for {want:.1}"
            );
        }
    }
}

/// Landmarks on the face's left (`_L` shapes) and right sides: iBUG-68 puts the subject's left
/// mouth corner at 54 and the right at 48; the rest are sorted by their side of the midline.
fn sides() -> (Vec<usize>, Vec<usize>) {
    let frames = generator()
        .generate_all(&params("high_smile", 2, ControlParams::default()))
        .unwrap();
    let lm = frames[0].landmarks.clone().unwrap();
    let mid = 0.5 * (lm[48][0] + lm[54][0]);
    let left_sign = (lm[54][0] - mid).signum();
    let (mut left, mut right) = (Vec::new(), Vec::new());
    for (i, p) in lm.iter().enumerate() {
        let x = (p[0] - mid) * left_sign;
        if x > 0.3 {
            left.push(i);
        } else if x < -0.3 {
            right.push(i);
        }
    }
    (left, right)
}

#[test]
fn asymmetry_weakens_the_requested_side() {
    let (left, right) = sides();
    assert!(left.len() > 10 && right.len() > 10);
    let side_mean = |track: &[Vec<[f32; 3]>], ids: &[usize]| -> f32 {
        let mut s = 0.0;
        for f in track {
            s += ids.iter().map(|&i| norm(&f[i])).sum::<f32>() / ids.len() as f32;
        }
        s / track.len() as f32
    };
    let sided = |label: &str, a: Option<f32>| {
        let c = ControlParams {
            asymmetry: a,
            ..ControlParams::default()
        };
        let t = landmark_tracks(&params(label, 30, c));
        (side_mean(&t, &left), side_mean(&t, &right))
    };
    // symmetric labels: the requested side moves less than the other
    for label in ["high_smile", "happy", "surprise"] {
        let (l, r) = sided(label, Some(0.5));
        assert!(
            l < r,
            "{label} asymmetry +0.5: left {l} not below right {r}"
        );
        let (l, r) = sided(label, Some(-0.5));
        assert!(
            r < l,
            "{label} asymmetry -0.5: right {r} not below left {l}"
        );
    }
    // a one-sided label: asymmetry still takes motion from the requested side
    let (l0, r0) = sided("mouth_side", None);
    let (l, r) = sided("mouth_side", Some(0.5));
    assert!(
        l / r < l0 / r0,
        "mouth_side +0.5: left/right {} not below {}",
        l / r,
        l0 / r0
    );
    let (l, r) = sided("mouth_side", Some(-0.5));
    assert!(
        l / r > l0 / r0,
        "mouth_side -0.5: left/right {} not above {}",
        l / r,
        l0 / r0
    );
}

#[test]
fn a_half_and_half_mix_lies_between_its_labels() {
    let pure = |label: &str| landmark_tracks(&params(label, 30, ControlParams::default()));
    for (a, b) in [("high_smile", "surprise"), ("mouth_open", "eyebrow")] {
        let (ta, tb) = (pure(a), pure(b));
        let c = ControlParams {
            mix: Some(vec![(a.into(), 0.5), (b.into(), 0.5)]),
            ..ControlParams::default()
        };
        let tm = landmark_tracks(&params(a, 30, c));
        let ab = track_distance(&ta, &tb);
        let (ma, mb) = (track_distance(&tm, &ta), track_distance(&tm, &tb));
        assert!(
            ma < ab && mb < ab,
            "{a}/{b}: mix-{a} {ma}, mix-{b} {mb}, {a}-{b} {ab}"
        );
    }
}

fn refused(c: ControlParams, profile: Profile) -> GenerateError {
    let mut p = params("happy", 10, c);
    p.profile = profile;
    generator().generate_all(&p).unwrap_err()
}

fn field_of(e: &GenerateError) -> &str {
    match e {
        GenerateError::Validation { field, .. } => field,
        other => panic!("not a refusal: {other}"),
    }
}

#[test]
fn bad_controls_are_refused_naming_the_field() {
    let timing = |onset, apex, offset| ControlParams {
        timing: Some(Timing {
            onset,
            apex,
            offset,
        }),
        ..ControlParams::default()
    };
    let mix = |m: &[(&str, f32)]| ControlParams {
        mix: Some(m.iter().map(|(n, w)| (n.to_string(), *w)).collect()),
        ..ControlParams::default()
    };
    let cases = [
        (timing(0.3, 0.3, 0.3), Profile::Return, "timing", "sum to 1"),
        (
            timing(0.6, 0.6, -0.2),
            Profile::Return,
            "timing",
            "non-negative",
        ),
        (
            timing(0.5, 0.3, 0.2),
            Profile::Hold,
            "timing",
            "offset must be 0",
        ),
        (
            timing(f32::NAN, 0.5, 0.5),
            Profile::Return,
            "timing",
            "finite",
        ),
        (
            mix(&[("happy", 1.2), ("sad", -0.2)]),
            Profile::Return,
            "label",
            "non-negative",
        ),
        (
            mix(&[("happy", 0.5), ("grumpy", 0.5)]),
            Profile::Return,
            "label",
            "unknown label",
        ),
        (
            mix(&[("happy", 0.5), ("sad", 0.2)]),
            Profile::Return,
            "label",
            "sum to 1",
        ),
        (mix(&[]), Profile::Return, "label", "at least one"),
        (
            ControlParams {
                asymmetry: Some(1.5),
                ..ControlParams::default()
            },
            Profile::Return,
            "asymmetry",
            "[-1, 1]",
        ),
    ];
    for (c, profile, field, text) in cases {
        let e = refused(c.clone(), profile);
        assert_eq!(field_of(&e), field, "{c:?}: {e}");
        assert!(e.to_string().contains(text), "{c:?}: `{e}` lacks `{text}`");
    }
}
