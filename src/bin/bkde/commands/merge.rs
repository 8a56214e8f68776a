//! `bkde merge`: the factor files of a sharded `bkde edmd` run (`--shard K/N
//! --save-factor F`) merged exactly, then solved and evaluated as the one-process run.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::args::DeviceArgs;
use bkde::kde::factor_file::FactorFile;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The shards' factor files, in any order (each shard once; files merged already count
    /// for the shards they hold).
    #[arg(required = true, value_name = "FILE")]
    files: Vec<PathBuf>,
    /// Run directory to write, as `bkde edmd --output-dir` writes it.
    #[arg(long, required_unless_present = "save_factor")]
    output_dir: Option<PathBuf>,
    /// Also (or only, without --output-dir) write the merged factor file: a run of
    /// consecutive shards may be merged in steps, on the machines that hold them.
    #[arg(long, value_name = "FILE")]
    save_factor: Option<PathBuf>,
    /// Replace the output directory even when another command wrote it.
    #[arg(long)]
    replace: bool,
    /// The device of the validation (the shards' pairs are in their files).
    #[command(flatten)]
    device: DeviceArgs,
}

pub fn exec(a: Args) -> Result<()> {
    if let Some(path) = &a.save_factor {
        bkde::report::output::check_output_file(path)?;
    }
    let files = a
        .files
        .iter()
        .map(|p| Ok((p.display().to_string(), FactorFile::read(p)?)))
        .collect::<bkde::Result<Vec<_>>>()?;
    let t = Instant::now();
    let merged = FactorFile::merge_all(files)?;
    let merge_s = t.elapsed().as_secs_f64();
    let name = if a.files.len() == 1 {
        a.files[0].display().to_string()
    } else {
        format!("the {} files merged", a.files.len())
    };
    let h = &merged.header;
    println!("merged {} ({} rows) in {merge_s:.3} s", h.label(), h.rows);
    if a.output_dir.is_some() {
        // A run needs every shard: nothing is written without them.
        merged.check_complete(&name)?;
    }
    if let Some(path) = &a.save_factor {
        bkde::report::output::write_atomic(path, &merged.to_bytes()?)?;
        println!("wrote {}", path.display());
    }
    let Some(output_dir) = a.output_dir else {
        return Ok(());
    };
    let args = h.args.clone().with_context(|| {
        format!(
            "{name} keeps no bkde edmd arguments (written by the Python package): fit it \
             there with bkde.dask or fit_edmd(factors=...)"
        )
    })?;
    let edmd = super::edmd::parse(&args)
        .with_context(|| format!("the bkde edmd arguments kept in {name}"))?
        .merged_into(output_dir, a.replace, a.device);
    super::edmd::exec_with(
        edmd,
        Some(super::edmd::MergedFile {
            file: &merged,
            name: &name,
            merge_s,
        }),
    )
}
