//! `data synth`: the synthetic ICT-4D dataset. Draws identities and per-sequence
//! motion from a seed, writes them as parameters (`dataset.json`), then
//! materialises every sequence's apex once to record per-label displacement
//! figures and the deformation transfer's effect in `manifest.json`.

use super::Profile;
use super::dataset::{DataError, Dataset, Split, split_identities};
use super::motion::{MotionConfig, MotionParams};
use super::recipe::RecipeBook;
use super::store::{
    self, Counts, DATASET_FILE, DATASET_FORMAT, DATASET_VERSION, FaceModelRef, FileHash,
    LabelDisplacement, MANIFEST_FILE, Manifest, MixPart, RecipesRef, SequenceKind, Splits,
    StoredDataset, StoredSource, SynthIdentity, SynthSequence, SyntheticStore, TransferChange,
};
use crate::face_model::{FaceModel, Region};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Default number of identities: 100 gives 75 training and 25 test identities
/// (and 4 folds of 25), about the paper's scale, in a few seconds.
pub const DEFAULT_IDENTITIES: usize = 100;
/// Default seed.
pub const DEFAULT_SEED: u64 = 2024;
/// Default sequences per (identity, label, profile).
pub const DEFAULT_SEQUENCES_PER_LABEL: usize = 1;

/// Default varied (and as many mixed) sequences per training identity and profile.
pub const DEFAULT_VARIATIONS: usize = 3;

/// Mixes blend their second label at a weight drawn from this range.
pub const MIX_WEIGHT_RANGE: [f32; 2] = [0.25, 0.75];

/// The label coordinate of variation `j`'s seeds: far above any label index, so that no
/// pure sequence's seed is reused.
const VARIATION_LABEL_BASE: usize = 1 << 20;

/// What `data synth` makes.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub face_model: PathBuf,
    pub region: Region,
    pub out: PathBuf,
    pub identities: usize,
    pub seed: u64,
    /// Sequences per identity, label and profile.
    pub sequences_per_label: usize,
    /// Recipe file; `None` for the embedded `assets/labels.toml`.
    pub labels: Option<PathBuf>,
    pub motion: MotionConfig,
    /// Per training identity and profile: this many varied sequences (one label, the wider
    /// controls of `motion_varied`) and as many two-label mixes.
    pub variations: usize,
    pub motion_varied: MotionConfig,
    /// Materialise every apex for the manifest's figures.
    pub stats: bool,
}

impl SynthOptions {
    pub fn new(face_model: PathBuf, out: PathBuf) -> Self {
        Self {
            face_model,
            region: Region::Narrow,
            out,
            identities: DEFAULT_IDENTITIES,
            seed: DEFAULT_SEED,
            sequences_per_label: DEFAULT_SEQUENCES_PER_LABEL,
            labels: None,
            motion: MotionConfig::default(),
            variations: DEFAULT_VARIATIONS,
            motion_varied: MotionConfig::varied(),
            stats: true,
        }
    }
}

/// Progress callback: (identities done, identities total).
pub type Progress<'a> = &'a (dyn Fn(usize, usize) + Sync);

/// Write the dataset and its manifest; returns the manifest.
pub fn synthesize(opts: &SynthOptions, progress: Progress<'_>) -> Result<Manifest, DataError> {
    if opts.identities == 0 || opts.sequences_per_label == 0 {
        return Err(DataError::Invalid(
            "--identities and --sequences-per-label must be at least 1".into(),
        ));
    }
    let bytes = std::fs::read(&opts.face_model).map_err(|error| DataError::Io {
        path: opts.face_model.clone(),
        error,
    })?;
    let model = FaceModel::from_bytes(&opts.face_model, &bytes, opts.region)?;
    let face_model = face_model_ref(&opts.face_model, &bytes, opts.region);
    let book = RecipeBook::load_or_embedded(opts.labels.as_deref(), &model.expression_names)?;
    let synthetic = draw(&model, &book, opts, face_model);
    let stored = StoredDataset {
        format: DATASET_FORMAT.into(),
        format_version: DATASET_VERSION,
        units: model.units.clone(),
        labels: book.label_names(),
        source: StoredSource::Synthetic(synthetic.clone()),
    };
    std::fs::create_dir_all(&opts.out).map_err(|error| DataError::Write {
        path: opts.out.clone(),
        error,
    })?;
    let json = serde_json::to_vec(&stored)
        .map_err(|e| DataError::Invalid(format!("cannot encode dataset: {e}")))?;
    let dataset_path = opts.out.join(DATASET_FILE);
    store::write_atomic(&dataset_path, &json)?;
    tracing::info!(path = %dataset_path.display(), bytes = json.len(), sequences = synthetic.sequences.len(), "wrote dataset parameters");

    let count_kind = |k: SequenceKind| synthetic.sequences.iter().filter(|q| q.kind == k).count();
    let counts = Counts {
        varied_sequences: count_kind(SequenceKind::Varied),
        mixed_sequences: count_kind(SequenceKind::Mix),
        identities: opts.identities,
        labels: book.labels.len(),
        profiles: Profile::ALL.len(),
        sequences_per_label: Some(opts.sequences_per_label),
        sequences: synthetic.sequences.len(),
        vertices: model.neutral.vertices.len(),
        triangles: model.neutral.faces.len(),
        landmarks: model.landmarks.len(),
        expression_shapes: Some(model.expression_count()),
        identity_modes: Some(model.identity_modes()),
    };
    let units = model.units.clone();
    let dataset = Dataset::from_synthetic(&opts.out, stored.labels.clone(), synthetic, model)?;
    let (apex, transfer) = if opts.stats {
        apex_statistics(&dataset, progress)?
    } else {
        (Vec::new(), None)
    };
    let (sha, size) = store::sha256_file(&dataset_path)?;
    let manifest = Manifest {
        format: "fc4dfs-dataset-manifest".into(),
        format_version: DATASET_VERSION,
        kind: "synthetic-ict".into(),
        generator: format!("fc4dfs {} data synth", env!("CARGO_PKG_VERSION")),
        seed: Some(opts.seed),
        units,
        face_model: dataset.face_model_ref().cloned(),
        recipes: Some(RecipesRef {
            file: book.file.clone(),
            sha256: book.sha256.clone(),
        }),
        counts,
        labels: stored.labels,
        profiles: Profile::ALL
            .iter()
            .map(|p| p.as_str().to_string())
            .collect(),
        splits: splits_of(&dataset),
        motion: Some(opts.motion.clone()),
        motion_varied: (opts.variations > 0).then(|| opts.motion_varied.clone()),
        files: vec![FileHash {
            file: DATASET_FILE.into(),
            sha256: sha,
            bytes: size,
        }],
        apex_displacement_mm: apex,
        transfer,
    };
    write_manifest(&opts.out, &manifest)?;
    Ok(manifest)
}

/// Write `manifest.json` (pretty, trailing newline).
pub fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), DataError> {
    let mut text = serde_json::to_string_pretty(manifest)
        .map_err(|e| DataError::Invalid(format!("cannot encode manifest: {e}")))?;
    text.push('\n');
    store::write_atomic(&dir.join(MANIFEST_FILE), text.as_bytes())
}

/// The identity splits and their sequence counts.
pub fn splits_of(dataset: &Dataset) -> Splits {
    let n = dataset.identity_count();
    Splits {
        train_identities: split_identities(n, Split::Train),
        test_identities: split_identities(n, Split::Test),
        folds: (0..super::dataset::FOLDS)
            .map(|k| split_identities(n, Split::FoldTest(k)))
            .collect(),
        train_sequences: dataset.split(Split::Train).len(),
        test_sequences: dataset.split(Split::Test).len(),
    }
}

fn face_model_ref(path: &Path, bytes: &[u8], region: Region) -> FaceModelRef {
    let absolute = std::fs::canonicalize(path)
        .or_else(|_| std::path::absolute(path))
        .unwrap_or_else(|_| path.to_path_buf());
    FaceModelRef {
        path: path.display().to_string(),
        absolute_path: absolute.display().to_string(),
        sha256: crate::files::sha256_hex(bytes),
        region,
    }
}

/// Identities and sequences: identity-major, then label, profile, repeat.
fn draw(
    model: &FaceModel,
    book: &RecipeBook,
    opts: &SynthOptions,
    face_model: FaceModelRef,
) -> SyntheticStore {
    let identities: Vec<SynthIdentity> = (0..opts.identities as u64)
        .map(|i| SynthIdentity {
            stream: i,
            coefficients: model.sample_identity(opts.seed, i),
        })
        .collect();
    let mut sequences = Vec::new();
    for identity in 0..opts.identities {
        for (label, recipe) in book.labels.iter().enumerate() {
            for profile in Profile::ALL {
                for k in 0..opts.sequences_per_label {
                    let seed = sequence_seed(opts.seed, identity, label, profile, k);
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let motion = MotionParams::sample(recipe, profile, &opts.motion, &mut rng);
                    sequences.push(SynthSequence {
                        identity,
                        label,
                        profile,
                        seed,
                        motion,
                        kind: SequenceKind::Pure,
                        mix: None,
                    });
                }
            }
        }
    }
    for identity in split_identities(opts.identities, Split::Train) {
        for profile in Profile::ALL {
            for j in 0..opts.variations {
                sequences.push(draw_variation(book, opts, identity, profile, j, false));
                sequences.push(draw_variation(book, opts, identity, profile, j, true));
            }
        }
    }
    SyntheticStore {
        face_model,
        seed: opts.seed,
        identities,
        sequences,
    }
}

/// Variation `j` of a training identity and profile: a random label (and, for a mix, a second
/// one and its weight) with controls from the varied ranges. Seeded by its coordinates.
fn draw_variation(
    book: &RecipeBook,
    opts: &SynthOptions,
    identity: usize,
    profile: Profile,
    j: usize,
    mixed: bool,
) -> SynthSequence {
    let k = usize::from(mixed);
    let seed = sequence_seed(opts.seed, identity, VARIATION_LABEL_BASE + j, profile, k);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = book.labels.len();
    let label = rng.random_range(0..n);
    let (recipe, mix) = if mixed && n > 1 {
        let other = (label + rng.random_range(1..n)) % n;
        let w =
            MIX_WEIGHT_RANGE[0] + (MIX_WEIGHT_RANGE[1] - MIX_WEIGHT_RANGE[0]) * rng.random::<f32>();
        (
            book.labels[label].blend(&book.labels[other], w),
            Some(MixPart {
                label: other,
                weight: w,
            }),
        )
    } else {
        (book.labels[label].clone(), None)
    };
    let motion = MotionParams::sample(&recipe, profile, &opts.motion_varied, &mut rng);
    SynthSequence {
        identity,
        label,
        profile,
        seed,
        motion,
        kind: if mix.is_some() {
            SequenceKind::Mix
        } else {
            SequenceKind::Varied
        },
        mix,
    }
}

/// A sequence's motion seed from the dataset seed and its coordinates.
pub fn sequence_seed(seed: u64, identity: usize, label: usize, profile: Profile, k: usize) -> u64 {
    [
        identity as u64,
        label as u64,
        profile.index() as u64,
        k as u64,
    ]
    .iter()
    .fold(splitmix64(seed ^ 0x4d46_4453_3444_4653), |h, &x| {
        splitmix64(h ^ x)
    })
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Per label: mean and max per-vertex displacement at apex (mm); and for a
/// synthetic dataset, how much deformation transfer changed the generic offsets.
/// Identities run in parallel; results are reduced in order (reproducible).
pub fn apex_statistics(
    dataset: &Dataset,
    progress: Progress<'_>,
) -> Result<(Vec<LabelDisplacement>, Option<TransferChange>), DataError> {
    let n = dataset.identity_count();
    let mut by_identity: Vec<Vec<usize>> = vec![Vec::new(); n];
    for s in dataset.sequences().iter().filter(|s| s.kind.is_pure()) {
        by_identity[s.identity].push(s.index);
    }
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_identity: Vec<IdentityStats> = by_identity
        .par_iter()
        .enumerate()
        .map(|(identity, seqs)| {
            let r = identity_stats(dataset, identity, seqs);
            dataset.clear_cache(identity);
            let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(d, n);
            r
        })
        .collect::<Result<_, _>>()?;
    let labels = dataset.labels();
    let mut sums = vec![(0usize, 0.0f64, 0.0f64); labels.len()];
    let (mut rel_sum, mut rel_l1_sum, mut rel_count, mut max_change) = (0.0, 0.0, 0usize, 0.0f64);
    for st in &per_identity {
        for &(label, mean, max) in &st.sequences {
            let e = &mut sums[label];
            e.0 += 1;
            e.1 += mean;
            e.2 = e.2.max(max);
        }
        for c in &st.transfer {
            rel_sum += c.relative;
            rel_l1_sum += c.relative_l1;
            rel_count += 1;
            max_change = max_change.max(c.max * 10.0);
        }
    }
    let apex = labels
        .iter()
        .zip(&sums)
        .map(|(label, &(count, sum, max))| LabelDisplacement {
            label: label.clone(),
            sequences: count,
            mean_mm: round3(if count > 0 { sum / count as f64 } else { 0.0 }),
            max_mm: round3(max),
        })
        .collect();
    let transfer = (rel_count > 0).then(|| TransferChange {
        identities: n,
        mean_relative_change: (rel_sum / rel_count as f64 * 1e5).round() / 1e5,
        mean_relative_change_l1: (rel_l1_sum / rel_count as f64 * 1e5).round() / 1e5,
        max_change_mm: round3(max_change),
    });
    Ok((apex, transfer))
}

struct IdentityStats {
    /// (label, mean mm, max mm) per sequence.
    sequences: Vec<(usize, f64, f64)>,
    /// Per shape.
    transfer: Vec<Change>,
}

fn identity_stats(
    dataset: &Dataset,
    identity: usize,
    seqs: &[usize],
) -> Result<IdentityStats, DataError> {
    let neutral = dataset.neutral(identity)?;
    let mut sequences = Vec::with_capacity(seqs.len());
    for &s in seqs {
        let mesh = dataset.mesh_at(s, dataset.apex_time(s)?)?;
        let (mut sum, mut max) = (0.0f64, 0.0f64);
        for (a, b) in mesh.iter().zip(&neutral) {
            let d = dist(a, b) * 10.0;
            sum += d;
            max = max.max(d);
        }
        sequences.push((
            dataset.sequences()[s].label,
            sum / mesh.len().max(1) as f64,
            max,
        ));
    }
    let mut transfer = Vec::new();
    if let Some(model) = dataset.face_model() {
        let shapes = dataset.transferred_shapes(identity)?;
        for (u, d) in shapes.iter().zip(&model.expression_basis) {
            transfer.extend(relative_change(u, d));
        }
    }
    Ok(IdentityStats {
        sequences,
        transfer,
    })
}

/// How far transferred offsets `u` are from the generic `d`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Change {
    /// `||u - d|| / ||d||` (Euclidean norms over all vertices).
    pub relative: f64,
    /// `sum_i |u_i - d_i| / sum_i |d_i|`.
    pub relative_l1: f64,
    /// `max_i |u_i - d_i|`, in the mesh's units.
    pub max: f64,
}

/// The change from `d` to `u`; `None` for an all-zero `d`.
pub fn relative_change(u: &[[f32; 3]], d: &[[f32; 3]]) -> Option<Change> {
    let (mut e1, mut d1, mut e2, mut d2, mut max) = (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (a, b) in u.iter().zip(d) {
        let e = dist(a, b);
        let n = dist(b, &[0.0; 3]);
        (e1, d1, e2, d2) = (e1 + e, d1 + n, e2 + e * e, d2 + n * n);
        max = max.max(e);
    }
    (d1 > 1e-9).then(|| Change {
        relative: (e2 / d2).sqrt(),
        relative_l1: e1 / d1,
        max,
    })
}

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let d: [f64; 3] = std::array::from_fn(|k| a[k] as f64 - b[k] as f64);
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_seeds_differ_by_coordinate() {
        let a = sequence_seed(1, 0, 0, Profile::Return, 0);
        assert_eq!(a, sequence_seed(1, 0, 0, Profile::Return, 0));
        for b in [
            sequence_seed(2, 0, 0, Profile::Return, 0),
            sequence_seed(1, 1, 0, Profile::Return, 0),
            sequence_seed(1, 0, 1, Profile::Return, 0),
            sequence_seed(1, 0, 0, Profile::Hold, 0),
            sequence_seed(1, 0, 0, Profile::Return, 1),
        ] {
            assert_ne!(a, b);
        }
    }

    #[test]
    fn relative_change_measures_norm_ratios() {
        let d = vec![[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
        let u = vec![[1.1, 0.0, 0.0], [0.0, 2.2, 0.0]];
        let c = relative_change(&u, &d).unwrap();
        assert!((c.relative - 0.1).abs() < 1e-6);
        assert!((c.relative_l1 - 0.1).abs() < 1e-6);
        assert!((c.max - 0.2).abs() < 1e-6);
        let v = vec![[1.0, 0.0, 0.0], [0.0, 2.6, 0.0]];
        let c = relative_change(&v, &d).unwrap();
        assert!((c.relative - 0.6 / 5.0f64.sqrt()).abs() < 1e-6);
        assert!((c.relative_l1 - 0.2).abs() < 1e-6);
        assert_eq!(relative_change(&d, &[[0.0; 3], [0.0; 3]]), None);
    }
}
