//! Diagnostic: E_mesh and the surface-quality measures of decoder weight files on one identity fold, with ground-truth landmarks.
//!
//! `cargo run --release --example decoder_quality -- FOLD STRIDE FILE.safetensors...` (each file
//! beside its `.json` decoder spec, as `train decoder` writes them; the bundle is
//! `models/default`, the data `data/ict4d`).
use std::path::{Path, PathBuf};

use fc4dfs::bundle::model::{DecoderSection, ModelBundle, load_decoder_file};
use fc4dfs::data::Dataset;
use fc4dfs::eval::decoder_cv::{CvConfig, evaluate_fold};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let fold: usize = args.next().unwrap_or_else(|| "3".into()).parse()?;
    let stride: usize = args.next().unwrap_or_else(|| "4".into()).parse()?;
    let files: Vec<PathBuf> = args.map(PathBuf::from).collect();
    let ds = Dataset::open(Path::new("data/ict4d"))?;
    let bundle = ModelBundle::load(Path::new("models/default"))?;
    let cfg = CvConfig { frames: 10, stride };
    for path in files {
        let section: DecoderSection =
            serde_json::from_str(&std::fs::read_to_string(path.with_extension("json"))?)?;
        let decoder = load_decoder_file(&path, &section, &bundle.topology)?;
        let started = std::time::Instant::now();
        let r = evaluate_fold(&ds, &bundle.normalizer, 10.0, decoder.as_dyn(), fold, &cfg)?;
        let q = r.quality.summary(ds.labels());
        if std::env::var_os("PER_LABEL").is_some() {
            for l in &q.per_label {
                println!(
                    "  {:14} noise {:.3} flips {:+.3} pp",
                    l.label,
                    l.noise_ratio.unwrap_or(f64::NAN),
                    l.extra_flips_pp
                );
            }
        }
        let prior = match &decoder {
            fc4dfs::bundle::model::Decoder::Miad(m) => m
                .prior_only()
                .map(|p| evaluate_fold(&ds, &bundle.normalizer, 10.0, p, fold, &cfg))
                .transpose()?,
            _ => None,
        };
        println!(
            "{}: E_mesh {:.4} mm, noise median {:.3} max {:.3} ({}), flips max {:.3} pp ({}), LVE {:.3} mm, jerk {:.3}; {} sequences in {:.0} s{}",
            path.display(),
            r.stats.mean(),
            q.noise_ratio_median.unwrap_or(f64::NAN),
            q.noise_ratio_max.unwrap_or(f64::NAN),
            q.noise_ratio_max_label.unwrap_or_default(),
            q.extra_flips_pp_max.unwrap_or(f64::NAN),
            q.extra_flips_max_label.unwrap_or_default(),
            q.lve_mm.unwrap_or(f64::NAN),
            q.jerk_ratio.unwrap_or(f64::NAN),
            r.sequences,
            started.elapsed().as_secs_f64(),
            prior.map_or(String::new(), |p| format!(
                "; its prior alone: E_mesh {:.4} mm",
                p.stats.mean()
            )),
        );
    }
    Ok(())
}
