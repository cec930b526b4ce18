//! Diagnostic: E_mesh of the bundle's decoder with ground-truth landmarks vs. predicting zero displacement.
use candle_core::{Device, Tensor};
use fc4dfs::bundle::model::ModelBundle;
use fc4dfs::data::{Dataset, Split};
use fc4dfs::mesh::gather_points;

fn main() -> anyhow::Result<()> {
    let ds = Dataset::open(std::path::Path::new("data/ict4d"))?;
    let b = ModelBundle::load(std::path::Path::new(
        &std::env::args()
            .nth(1)
            .unwrap_or_else(|| "models/default".into()),
    ))?;
    let norm = b.normalizer;
    let dec = b.decoder.as_dyn();
    let ids = b.topology.landmarks.clone();
    let (mut e_dec, mut e_zero, mut e_train, mut cnt) = (0f64, 0f64, 0f64, 0usize);
    let test = ds.split(Split::Test);
    let train = ds.split(Split::Train);
    for (k, &seq) in test
        .iter()
        .step_by(37)
        .take(8)
        .chain(train.iter().step_by(301).take(4))
        .enumerate()
    {
        let s = ds.sample(seq, 10)?;
        let nz = |p: &[[f32; 3]]| norm.normalize_flat(p);
        let m0 = Tensor::from_vec(nz(&s.neutral), (1, s.neutral.len(), 3), &Device::Cpu)?;
        let f = dec.encode(&m0)?;
        let lm0 = gather_points(&s.neutral, &ids);
        let lm0t = Tensor::from_vec(nz(&lm0), (68, 3), &Device::Cpu)?;
        let lms: Vec<f32> = s.frames[1..]
            .iter()
            .flat_map(|m| nz(&gather_points(m, &ids)))
            .collect();
        let lmt = Tensor::from_vec(lms, (9, 68, 3), &Device::Cpu)?;
        let d = dec
            .decode(&f, &lmt.broadcast_sub(&lm0t)?, &lm0t)?
            .to_vec3::<f32>()?;
        let (mut a, mut z) = (0f64, 0f64);
        for (t, frame) in d.iter().enumerate() {
            for (v, p) in frame.iter().enumerate() {
                let gt: Vec<f32> = (0..3)
                    .map(|c| s.frames[t + 1][v][c] - s.neutral[v][c])
                    .collect();
                let pr: Vec<f32> = (0..3).map(|c| p[c] * norm.scale).collect();
                a += ((0..3).map(|c| (gt[c] - pr[c]).powi(2)).sum::<f32>().sqrt() * 10.0) as f64;
                z += ((0..3).map(|c| gt[c].powi(2)).sum::<f32>().sqrt() * 10.0) as f64;
            }
        }
        let n = (d.len() * d[0].len()) as f64;
        if k < 8 {
            e_dec += a / n;
            e_zero += z / n;
            cnt += 1;
        } else {
            e_train += a / n;
        }
        println!(
            "seq {seq} label {} dec {:.3} mm zero {:.3} mm",
            s.info.label,
            a / n,
            z / n
        );
    }
    println!(
        "test mean: decoder {:.3} mm, zero {:.3} mm; train(4) decoder {:.3}",
        e_dec / cnt as f64,
        e_zero / cnt as f64,
        e_train / 4.0
    );
    Ok(())
}
