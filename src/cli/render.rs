//! `fc4dfs render`: a contact-sheet PNG of one mesh or of directories of mesh frames (one row
//! each), or of a dataset identity's sequences.

use anyhow::bail;
use fc4dfs::mesh::Mesh;
use fc4dfs::mesh::io::{list_mesh_files, read_mesh};
use fc4dfs::render::{even_subset, render_sheet, save_png};
use std::path::{Path, PathBuf};

/// Arguments of `fc4dfs render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// A mesh file (.obj or .ply), or a directory of them: one frame per file,
    /// in natural name order, drawn as one row. Repeat `--in` for more rows (one per input,
    /// each labelled with its name), e.g. several seeds or timings of one label.
    #[arg(long = "in", env = "FC4DFS_RENDER_IN", required = true, num_args = 1.., value_delimiter = ',')]
    pub inputs: Vec<PathBuf>,
    /// The PNG to write.
    #[arg(long, env = "FC4DFS_RENDER_OUT")]
    pub out: PathBuf,
    /// Side of each square cell, in pixels.
    #[arg(long, default_value_t = 256, env = "FC4DFS_RENDER_CELL",
          value_parser = clap::value_parser!(u32).range(8..=4096))]
    pub cell: u32,
    /// Show at most this many frames, evenly spaced (first and last kept).
    #[arg(long, env = "FC4DFS_RENDER_MAX_FRAMES")]
    pub max_frames: Option<usize>,
    /// When `--in` is a dataset directory: the identity whose sequences are drawn, one row per
    /// label (`return` profile, 30 frames).
    #[arg(long, default_value_t = 0, env = "FC4DFS_RENDER_IDENTITY")]
    pub identity: usize,
}

/// Render the inputs to a contact sheet (one row each) and write it as PNG.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    if let [input] = args.inputs.as_slice()
        && input.join("dataset.json").is_file()
    {
        return render_dataset(&args, input);
    }
    let (mut rows, mut labels) = (Vec::new(), Vec::new());
    let (mut shown, mut total) = (0, 0);
    for input in &args.inputs {
        let files = input_files(input)?;
        let keep = even_subset(files.len(), args.max_frames.unwrap_or(files.len()));
        let frames = keep
            .iter()
            .filter_map(|&i| files.get(i))
            .map(|p| read_mesh(p))
            .collect::<Result<Vec<Mesh>, _>>()?;
        shown += keep.len();
        total += files.len();
        rows.push(frames);
        labels.push(row_label(input));
    }
    let image = render_sheet(&rows, args.cell, Some(&labels))?;
    save_png(&image, &args.out)?;
    tracing::info!(
        "wrote {} ({} x {} px, {} rows, {} of {} frames)",
        args.out.display(),
        image.width(),
        image.height(),
        rows.len(),
        shown,
        total
    );
    Ok(())
}

/// The mesh files named by `--in`: the file itself, or a directory's mesh files.
fn input_files(input: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if input.is_dir() {
        let files = list_mesh_files(input)?;
        if files.is_empty() {
            bail!(
                "{}: no .obj or .ply files in this directory",
                input.display()
            );
        }
        Ok(files)
    } else if input.is_file() {
        Ok(vec![input.to_path_buf()])
    } else {
        bail!("{}: no such file or directory", input.display())
    }
}

/// The row's label: the input's file or directory name.
fn row_label(input: &Path) -> String {
    input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| input.display().to_string())
}

/// Every label of one identity of a dataset, one row each.
fn render_dataset(args: &RenderArgs, input: &Path) -> anyhow::Result<()> {
    use fc4dfs::render::{Sequence, sheet_from_sequences};
    let ds = fc4dfs::data::Dataset::open(input)?;
    if args.identity >= ds.identity_count() {
        bail!(
            "--identity {} is out of range: the dataset has {} identities",
            args.identity,
            ds.identity_count()
        );
    }
    let mut rows = Vec::new();
    for (li, label) in ds.labels().iter().enumerate() {
        let seq = ds.sequences().iter().find(|s| {
            s.identity == args.identity
                && s.label == li
                && s.profile == fc4dfs::data::Profile::Return
        });
        if let Some(seq) = seq {
            rows.push((label.clone(), ds.sample(seq.index, 30)?.frames));
        }
    }
    let faces = &ds.template().faces;
    let seqs: Vec<Sequence> = rows
        .iter()
        .map(|(label, frames)| Sequence {
            label: Some(label),
            faces,
            frames,
            colors: None,
        })
        .collect();
    let image = sheet_from_sequences(&seqs, args.cell, Some(args.max_frames.unwrap_or(7)))?;
    save_png(&image, &args.out)?;
    tracing::info!("wrote {} ({} rows)", args.out.display(), seqs.len());
    Ok(())
}
