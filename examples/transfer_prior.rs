//! Diagnostic: the shipped linear prior with its output basis moved onto each neutral by deformation transfer, against the plain prior (ground-truth landmarks, one fold).
//!
//! `cargo run --release --example transfer_prior -- FOLD STRIDE` (bundle `models/default`,
//! data `data/ict4d`; `PER_LABEL=1` prints each label's flips). The exploration behind
//! `train decoder --prior-transfer-blend`: `SHIPPED_TRANSFER=1` also moves the shipped prior's
//! own basis onto each neutral; `REFIT_FRAMES=N` (`REFIT_K`, `REFIT_RIDGE`) refits two priors on
//! N frames of every training sequence, on the displacements as they are and carried back onto
//! the template, and measures the carried-back one transferred, untransferred and blended 0.25 and
//! 0.5 with the plain one; `ROUNDTRIP=1` stops after the first identity's carry-back and
//! forward-again error.
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor};
use fc4dfs::bundle::model::ModelBundle;
use fc4dfs::data::Dataset;
use fc4dfs::eval::decoder_cv::{CvConfig, evaluate_fold};
use fc4dfs::face_model::DeformationTransfer;
use fc4dfs::mesh::Mesh;
use fc4dfs::nn::decoders::linear_map::LinearMapFit;
use fc4dfs::nn::decoders::{IdentityFeatures, MeshDecoder, Result as DecResult};

struct TransferPrior {
    lm_mean: Tensor,
    coef: Tensor,
    /// `[K + 1]` generic shapes: the basis rows, then the mean displacement.
    transfer: DeformationTransfer,
    k: usize,
    vertices: usize,
    /// Transfer off: the plain prior (the same maths, for a like-for-like check).
    plain: bool,
    cache: Mutex<HashMap<u64, Arc<(Tensor, Tensor)>>>,
    /// Correction mode: the plain prior's output plus this prior's transferred basis minus
    /// its mean over the training identities (`[basis, mean]` of the plain prior, the mean
    /// transferred basis and mean).
    correction: Option<(Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)>,
    blend: Option<f64>,
}

fn key(v: &[f32]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for x in v {
        x.to_bits().hash(&mut h);
    }
    h.finish()
}

impl TransferPrior {
    fn moved(&self, neutral: &Tensor) -> DecResult<Arc<(Tensor, Tensor)>> {
        let flat: Vec<f32> = neutral.flatten_all()?.to_vec1()?;
        let k = key(&flat);
        if let Some(hit) = self.cache.lock().unwrap().get(&k) {
            return Ok(hit.clone());
        }
        let verts: Vec<[f32; 3]> = flat.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        let shapes: Vec<Vec<[f32; 3]>> = if self.plain {
            (0..=self.k)
                .map(|s| self.transfer.generic_offsets(s).unwrap().to_vec())
                .collect()
        } else {
            self.transfer.transfer_all(&verts).unwrap()
        };
        let flat_shapes: Vec<f32> = shapes.iter().flatten().flatten().copied().collect();
        let all = Tensor::from_vec(flat_shapes, (self.k + 1, 3 * self.vertices), &Device::Cpu)?;
        let basis = all.narrow(0, 0, self.k)?;
        let mean = all.narrow(0, self.k, 1)?;
        let out = Arc::new((basis, mean));
        self.cache.lock().unwrap().insert(k, out.clone());
        Ok(out)
    }
}

impl MeshDecoder for TransferPrior {
    fn vertex_count(&self) -> usize {
        self.vertices
    }
    fn encode(&self, neutral: &Tensor) -> DecResult<IdentityFeatures> {
        IdentityFeatures::neutral_only(neutral, self.vertices)
    }
    fn decode(&self, f: &IdentityFeatures, delta_lm: &Tensor, _lm0: &Tensor) -> DecResult<Tensor> {
        let t = delta_lm.dims()[0];
        let x = delta_lm.reshape((t, ()))?;
        let m = self.moved(&f.neutral)?;
        let d = match &self.correction {
            None => x
                .broadcast_sub(&self.lm_mean)?
                .matmul(&self.coef)?
                .matmul(&m.0)?
                .broadcast_add(&m.1)?,
            Some((plm, pc, pb, pm, _tb, _tm)) => {
                let beta = self.blend.unwrap_or(0.0);
                let plain = x
                    .broadcast_sub(plm)?
                    .matmul(pc)?
                    .matmul(pb)?
                    .broadcast_add(pm)?;
                let moved = x
                    .broadcast_sub(&self.lm_mean)?
                    .matmul(&self.coef)?
                    .matmul(&m.0)?
                    .broadcast_add(&m.1)?;
                ((plain * (1.0 - beta))? + (moved * beta)?)?
            }
        };
        Ok(d.reshape((t, self.vertices, 3))?)
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let fold: usize = args.next().unwrap_or_else(|| "3".into()).parse()?;
    let stride: usize = args.next().unwrap_or_else(|| "2".into()).parse()?;
    let ds = Dataset::open(Path::new("data/ict4d"))?;
    let bundle = ModelBundle::load(Path::new("models/default"))?;
    let w = candle_core::safetensors::load("models/default/miadnet.safetensors", &Device::Cpu)?;
    let get = |n: &str| -> anyhow::Result<Tensor> {
        Ok(w.get(n)
            .ok_or_else(|| anyhow::anyhow!("no {n}"))?
            .to_dtype(DType::F32)?)
    };
    let (lm_mean, coef, basis, mesh_mean) = (
        get("prior.lm_mean")?,
        get("prior.coef")?,
        get("prior.basis")?,
        get("prior.mesh_mean")?,
    );
    let (_, nv) = basis.dims2()?;
    let vertices = nv / 3;
    let norm = bundle.normalizer;
    // The DT's generic face: the ICT neutral the data's identities are offsets from.
    let generic = fc4dfs::bundle::arkit_basis::ArkitBasisFile::load(
        Path::new("models/default/arkit_basis.safetensors"),
        vertices,
    )?;
    let generic = Mesh {
        vertices: generic.neutral.iter().map(|&p| norm.normalize(p)).collect(),
        faces: bundle.topology.template.faces.clone(),
    };
    let rows: Vec<Vec<f32>> = basis.to_vec2()?;
    let mut shapes: Vec<Vec<[f32; 3]>> = rows
        .iter()
        .map(|r| r.chunks(3).map(|c| [c[0], c[1], c[2]]).collect())
        .collect();
    let mm: Vec<f32> = mesh_mean.flatten_all()?.to_vec1()?;
    shapes.push(mm.chunks(3).map(|c| [c[0], c[1], c[2]]).collect());
    let cfg = CvConfig { frames: 10, stride };
    let mut correction = None;
    let mut blends: Vec<f64> = Vec::new();
    let mut priors = vec![(
        true,
        lm_mean.clone(),
        coef.clone(),
        shapes.clone(),
        "shipped plain",
    )];
    if std::env::var_os("SHIPPED_TRANSFER").is_some() {
        priors.push((
            false,
            lm_mean.clone(),
            coef.clone(),
            shapes.clone(),
            "shipped transferred",
        ));
    }
    if let Ok(n) = std::env::var("REFIT_FRAMES") {
        let n: usize = n.parse()?;
        let comps: usize = std::env::var("REFIT_K").map_or(Ok(100), |s| s.parse())?;
        let ridge: f64 = std::env::var("REFIT_RIDGE").map_or(Ok(1e-4), |s| s.parse())?;
        let [a, b] = refit(&ds, &norm, &generic, n, comps, ridge)?;
        let dt = DeformationTransfer::new(&generic, &b.2)?;
        let train_ids: std::collections::BTreeSet<usize> = ds
            .split(fc4dfs::data::Split::Train)
            .into_iter()
            .map(|s| ds.sequences()[s].identity)
            .collect();
        let kb = b.2.len() - 1;
        let mut acc = vec![0f64; b.2.len() * nv];
        for &id in &train_ids {
            let smp = ds.sample(
                ds.split(fc4dfs::data::Split::Train)
                    .into_iter()
                    .find(|&s| ds.sequences()[s].identity == id)
                    .unwrap(),
                2,
            )?;
            let neutral: Vec<[f32; 3]> = smp.neutral.iter().map(|&p| norm.normalize(p)).collect();
            for (j, v) in dt
                .transfer_all(&neutral)?
                .iter()
                .flatten()
                .flatten()
                .enumerate()
            {
                acc[j] += f64::from(*v) / train_ids.len() as f64;
            }
            ds.clear_cache(id);
        }
        let acc: Vec<f32> = acc.iter().map(|&v| v as f32).collect();
        let all = Tensor::from_vec(acc, (kb + 1, nv), &Device::Cpu)?;
        let pb: Vec<f32> = a.2[..kb.min(a.2.len() - 1)]
            .iter()
            .flatten()
            .flatten()
            .copied()
            .collect();
        let ka = a.2.len() - 1;
        let pbt = Tensor::from_vec(pb, (ka, nv), &Device::Cpu)?;
        let pmt = Tensor::from_vec(
            a.2[ka].iter().flatten().copied().collect::<Vec<f32>>(),
            (1, nv),
            &Device::Cpu,
        )?;
        correction = Some((
            a.0.clone(),
            a.1.clone(),
            pbt,
            pmt,
            all.narrow(0, 0, kb)?,
            all.narrow(0, kb, 1)?,
        ));
        priors.push((true, a.0, a.1, a.2, "refit plain"));
        priors.push((
            false,
            b.0.clone(),
            b.1.clone(),
            b.2.clone(),
            "refit generic-frame, transferred",
        ));
        priors.push((
            true,
            b.0.clone(),
            b.1.clone(),
            b.2.clone(),
            "refit generic-frame, not transferred",
        ));
        for beta in [0.25f64, 0.5] {
            blends.push(beta);
        }
        priors.push((false, b.0.clone(), b.1.clone(), b.2.clone(), "blend 0.25"));
        priors.push((false, b.0, b.1, b.2, "blend 0.5"));
    }
    for (plain, lm_mean, coef, shapes, name) in priors {
        let k = coef.dims2()?.1;
        let dec = TransferPrior {
            lm_mean,
            coef,
            transfer: DeformationTransfer::new(&generic, &shapes)?,
            k,
            vertices,
            plain,
            cache: Mutex::new(HashMap::new()),
            correction: if name.starts_with("blend") {
                correction.clone()
            } else {
                None
            },
            blend: name.strip_prefix("blend ").map(|b| b.parse().unwrap()),
        };
        let started = std::time::Instant::now();
        let r = evaluate_fold(&ds, &norm, 10.0, &dec, fold, &cfg)?;
        let q = r.quality.summary(ds.labels());
        if std::env::var_os("PER_LABEL").is_some() {
            for l in &q.per_label {
                println!(
                    "  {:14} noise {:.3} flips {:+.3} pp tangles {:+.3}",
                    l.label,
                    l.noise_ratio.unwrap_or(f64::NAN),
                    l.extra_flips_pp,
                    l.extra_tangles_pp
                );
            }
        }
        println!(
            "{}: E_mesh {:.4} mm, noise median {:.3} max {:.3}, flips max {:.3} pp ({}), tangles max {:.3}, LVE {:.3} mm; {} sequences in {:.0} s",
            name,
            r.stats.mean(),
            q.noise_ratio_median.unwrap_or(f64::NAN),
            q.noise_ratio_max.unwrap_or(f64::NAN),
            q.extra_flips_pp_max.unwrap_or(f64::NAN),
            q.extra_flips_max_label.unwrap_or_default(),
            q.extra_tangles_pp_max.unwrap_or(f64::NAN),
            q.lve_mm.unwrap_or(f64::NAN),
            r.sequences,
            started.elapsed().as_secs_f64(),
        );
    }
    Ok(())
}

type Parts = (Tensor, Tensor, Vec<Vec<[f32; 3]>>);

fn to_points(v: &[f32]) -> Vec<[f32; 3]> {
    v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn parts_of(fit: &LinearMapFit, k: usize, ridge: f64) -> anyhow::Result<Parts> {
    let [mu_x, c, b, mu_y] = fit.fit(k, ridge)?;
    let mut shapes: Vec<Vec<[f32; 3]>> = b.to_vec2::<f32>()?.iter().map(|r| to_points(r)).collect();
    shapes.push(to_points(&mu_y.flatten_all()?.to_vec1::<f32>()?));
    Ok((mu_x, c, shapes))
}

/// Two priors fitted on the same training frames (`n` per sequence): on the identities'
/// displacements as they are, and on the displacements moved back onto the generic face.
fn refit(
    ds: &Dataset,
    norm: &fc4dfs::nn::landmarks::fc_lstm::LandmarkNormalizer,
    generic: &Mesh,
    n: usize,
    k: usize,
    ridge: f64,
) -> anyhow::Result<[Parts; 2]> {
    let started = std::time::Instant::now();
    let nv = 3 * generic.vertices.len();
    let mut plain = LinearMapFit::new(204, nv)?;
    let mut moved = LinearMapFit::new(204, nv)?;
    let train = ds.split(fc4dfs::data::Split::Train);
    let mut by_identity: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for s in train {
        by_identity
            .entry(ds.sequences()[s].identity)
            .or_default()
            .push(s);
    }
    for (id, seqs) in by_identity {
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        let mut neutral = Vec::new();
        for s in seqs {
            let smp = ds.sample(s, n)?;
            neutral = smp
                .neutral
                .iter()
                .map(|&p| norm.normalize(p))
                .collect::<Vec<_>>();
            let l0 = norm.normalize_flat(&smp.landmarks[0]);
            for t in 1..n {
                let l = norm.normalize_flat(&smp.landmarks[t]);
                xs.push(l.iter().zip(&l0).map(|(a, b)| a - b).collect::<Vec<f32>>());
                ys.push(
                    smp.frames[t]
                        .iter()
                        .zip(&smp.neutral)
                        .map(|(a, b)| {
                            std::array::from_fn::<f32, 3, _>(|j| (a[j] - b[j]) / norm.scale)
                        })
                        .collect::<Vec<[f32; 3]>>(),
                );
            }
        }
        let own = Mesh {
            vertices: neutral,
            faces: generic.faces.clone(),
        };
        let back = DeformationTransfer::new(&own, &ys)?.transfer_all(&generic.vertices)?;
        if std::env::var_os("ROUNDTRIP").is_some() {
            let again = DeformationTransfer::new(generic, &back)?.transfer_all(&own.vertices)?;
            let (mut e, mut m, mut c) = (0f64, 0f64, 0usize);
            for (a, b) in again.iter().zip(&ys) {
                for (p, q) in a.iter().zip(b) {
                    e += f64::from(((0..3).map(|j| (p[j] - q[j]).powi(2)).sum::<f32>()).sqrt());
                    m += f64::from(((0..3).map(|j| q[j].powi(2)).sum::<f32>()).sqrt());
                    c += 1;
                }
            }
            let mm = f64::from(norm.scale) * 10.0;
            eprintln!(
                "round trip identity {id}: error {:.4} mm of displacement {:.4} mm",
                e / c as f64 * mm,
                m / c as f64 * mm
            );
            anyhow::bail!("round trip only");
        }
        let t = xs.len();
        let x = Tensor::from_vec(xs.concat(), (t, 204), &Device::Cpu)?;
        let flat =
            |v: &[Vec<[f32; 3]>]| -> Vec<f32> { v.iter().flatten().flatten().copied().collect() };
        plain.push(&x, &Tensor::from_vec(flat(&ys), (t, nv), &Device::Cpu)?)?;
        moved.push(&x, &Tensor::from_vec(flat(&back), (t, nv), &Device::Cpu)?)?;
        ds.clear_cache(id);
        eprintln!(
            "identity {id}: {t} frames, {:.0} s",
            started.elapsed().as_secs_f64()
        );
    }
    Ok([parts_of(&plain, k, ridge)?, parts_of(&moved, k, ridge)?])
}
