//! The diagnostic examples' panel-precision settings: an environment variable holding a comma
//! list of `prior=f16|f32` and `mlp=f16|f32` (`MiadNet::with_prior_precision`,
//! `with_mlp_precision`), applied to a bundle's decoder.

use fc4dfs::bundle::model::{Decoder, ModelBundle};
use fc4dfs::nn::ops::Precision;

/// `b` with its decoder's panel precisions set from the environment variable `var` (unset or
/// empty: the defaults).
pub fn with_settings(mut b: ModelBundle, var: &str) -> anyhow::Result<ModelBundle> {
    let spec = std::env::var(var).unwrap_or_default();
    if let Decoder::Miad(mut m) = b.decoder {
        for item in spec.split(',').filter(|s| !s.is_empty()) {
            let parse = |v: &str| v.parse::<Precision>().map_err(anyhow::Error::msg);
            m = match item.split_once('=') {
                Some(("prior", v)) => m.with_prior_precision(parse(v)?),
                Some(("mlp", v)) => m.with_mlp_precision(parse(v)?),
                _ => anyhow::bail!("{var}: unknown setting {item}"),
            };
        }
        b.decoder = Decoder::Miad(m);
    }
    Ok(b)
}
