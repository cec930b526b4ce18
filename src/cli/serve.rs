//! `fc4dfs serve`: the HTTP server (`docs/api.md`) over a model bundle.

use clap::{Args, ValueEnum};
use fc4dfs::core::Generator;
use fc4dfs::server::{self, ServerConfig};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Model bundle directory.
    #[arg(long, env = "FC4DFS_MODEL", default_value = "models/default")]
    pub model: PathBuf,
    /// Address to listen on.
    #[arg(long, env = "FC4DFS_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    /// Inference worker threads (default: the number of CPUs).
    #[arg(long, env = "FC4DFS_WORKERS")]
    pub workers: Option<usize>,
    /// Generation jobs that may wait for a worker; beyond it, 429.
    #[arg(long, env = "FC4DFS_QUEUE_DEPTH", default_value_t = 16)]
    pub queue_depth: usize,
    /// Generation requests served at once; beyond it, 429.
    #[arg(long, env = "FC4DFS_MAX_CONCURRENT", default_value_t = 64)]
    pub max_concurrent: usize,
    /// Most frames per sequence (the model's own limit also applies).
    #[arg(long, env = "FC4DFS_MAX_FRAMES", default_value_t = 600)]
    pub max_frames: usize,
    /// Most items per batch request.
    #[arg(long, env = "FC4DFS_MAX_BATCH_ITEMS", default_value_t = 16)]
    pub max_batch_items: usize,
    /// Largest request body, bytes; beyond it, 413.
    #[arg(long, env = "FC4DFS_BODY_LIMIT", default_value_t = 16 * 1024 * 1024)]
    pub body_limit: usize,
    /// Request deadline in seconds, queueing included.
    #[arg(long, env = "FC4DFS_REQUEST_TIMEOUT", default_value_t = 120)]
    pub request_timeout: u64,
    /// File holding the API key that guards /v1/* (Authorization: Bearer <key>).
    #[arg(long, env = "FC4DFS_API_KEY_FILE")]
    pub api_key_file: Option<PathBuf>,
    /// Log line format.
    #[arg(long, env = "FC4DFS_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Seconds in-flight streams may run after SIGTERM / Ctrl-C before the server exits.
    #[arg(long, env = "FC4DFS_DRAIN_GRACE", default_value_t = 30)]
    pub drain_grace: u64,
    /// Seconds a client may take no bytes of its response before its connection is closed.
    #[arg(long, env = "FC4DFS_WRITE_TIMEOUT", default_value_t = 30)]
    pub write_timeout: u64,
    /// MiB of finished JSON/GLB documents held for their clients at once; a finished document
    /// waits (within the request deadline) for room.
    #[arg(long, env = "FC4DFS_RESPONSE_BUDGET_MB", default_value_t = 256)]
    pub response_budget_mb: usize,
    /// Do not serve the web playground at `/` (its paths then answer 404 like unknown routes).
    #[arg(long, env = "FC4DFS_NO_UI")]
    pub no_ui: bool,
    /// The face model and limits of `neutral.mesh` requests (any topology, docs/fitting.md);
    /// without the face model file the server answers them 422.
    #[command(flatten)]
    pub fit: super::fit::FitSource,
    /// Fits of `neutral.mesh` requests kept, by a hash of the mesh.
    #[arg(long, env = "FC4DFS_FIT_CACHE", default_value_t = fc4dfs::server::fitting::DEFAULT_FIT_CACHE)]
    pub fit_cache: usize,
    /// The copies the decoder streams its linear prior and landmark MLP from: f16 (the
    /// default, half the bytes) or f32 (the stored weights as they are).
    #[arg(long, value_enum, default_value_t, env = "FC4DFS_DECODE_PRECISION")]
    pub decode_precision: super::DecodePrecision,
}

impl ServeArgs {
    fn config(&self) -> anyhow::Result<ServerConfig> {
        let api_key = self.api_key_file.as_deref().map(read_api_key).transpose()?;
        Ok(ServerConfig {
            addr: self.addr,
            workers: self
                .workers
                .unwrap_or_else(|| ServerConfig::default().workers)
                .max(1),
            queue_depth: self.queue_depth,
            max_concurrent: self.max_concurrent.max(1),
            max_frames: self.max_frames,
            max_batch_items: self.max_batch_items.max(1),
            body_limit: self.body_limit,
            request_timeout: Duration::from_secs(self.request_timeout.max(1)),
            api_key,
            drain_grace: Duration::from_secs(self.drain_grace),
            write_timeout: Duration::from_secs(self.write_timeout.max(1)),
            response_budget: self.response_budget_mb.max(1).saturating_mul(1024 * 1024),
            ui: !self.no_ui,
        })
    }
}

fn read_api_key(path: &Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("cannot read the API key file {}: {e}", path.display()))?;
    let key = text.trim().to_string();
    if key.is_empty() {
        anyhow::bail!("the API key file {} is empty", path.display());
    }
    Ok(key)
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let config = args.config()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("fc4dfs-http")
        .build()
        .map_err(|e| anyhow::anyhow!("cannot start the async runtime: {e}"))?;
    let (model, precision) = (args.model.clone(), args.decode_precision);
    runtime.block_on(server::run_with_fitting_loader(
        config,
        move || load_generator(&model, precision),
        move |generator| load_fitting(&args, generator),
    ))
}

/// The fitting of `neutral.mesh` requests, when the face model is there.
fn load_fitting(
    args: &ServeArgs,
    generator: &dyn Generator,
) -> anyhow::Result<Option<fc4dfs::server::fitting::Fitting>> {
    if !args.fit.face_model.is_file() {
        tracing::warn!(
            face_model = %args.fit.face_model.display(),
            "no face model: neutrals of other topologies (neutral.mesh) are refused"
        );
        return Ok(None);
    }
    let manifest = fc4dfs::bundle::manifest::Manifest::load(&args.model.join("manifest.json"))?;
    let model = super::fit::load_fit_model(
        &args.fit.face_model,
        &manifest.topology.region,
        generator.template(),
    )?;
    Ok(Some(fc4dfs::server::fitting::Fitting::new(
        Arc::new(model),
        args.fit.limits(),
        args.fit_cache,
    )))
}

/// Loads the bundle and wraps it in the generation pipeline. Called on a blocking thread after
/// the listener is bound; an error stops the server with its one-line message naming the file.
pub fn load_generator(
    dir: &Path,
    precision: super::DecodePrecision,
) -> anyhow::Result<Arc<dyn Generator>> {
    let manifest = dir.join("manifest.json");
    if !manifest.is_file() {
        anyhow::bail!(
            "no model bundle at {} ({} not found)",
            dir.display(),
            manifest.display()
        );
    }
    let generator = super::load_bundle_generator(dir, precision)?;
    tracing::info!(precision = precision.as_str(), "decode precision");
    Ok(Arc::new(generator))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn config(args: &[&str]) -> ServerConfig {
        let cli = Cli::try_parse_from(std::iter::once("serve").chain(args.iter().copied()))
            .expect("the flags parse");
        cli.serve.config().expect("a config")
    }

    #[test]
    fn the_decode_precision_is_f16_unless_f32_is_asked_for() {
        let parse = |args: &[&str]| {
            Cli::try_parse_from(std::iter::once("serve").chain(args.iter().copied()))
                .map(|c| c.serve.decode_precision)
        };
        assert_eq!(parse(&[]).unwrap(), super::super::DecodePrecision::F16);
        let f32 = parse(&["--decode-precision", "f32"]).unwrap();
        assert_eq!(f32, super::super::DecodePrecision::F32);
        assert!(parse(&["--decode-precision", "f64"]).is_err());
    }

    #[test]
    fn the_playground_is_on_unless_no_ui_is_given() {
        assert!(config(&[]).ui);
        assert!(!config(&["--no-ui"]).ui);
    }
}
