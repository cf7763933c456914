//! `pmp demo`: the main job on the embedded default (the real US-101 excerpt shipped in
//! `data/ngsim`).

use std::path::PathBuf;

use clap::Args;

/// Arguments of `pmp demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Directory for the run's outputs.
    #[arg(long, env = "PMP_OUT", default_value = "runs/default")]
    pub out: PathBuf,
    /// NGSIM data to run on; defaults to the embedded real US-101 excerpt.
    #[arg(long, env = "PMP_DATA")]
    pub data: Vec<PathBuf>,
}

/// The embedded default data: the real NGSIM US-101 excerpt.
pub fn embedded_data() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    root.join("data/ngsim/us101-0750-0805-subset.csv.gz")
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let files = if args.data.is_empty() { vec![embedded_data()] } else { args.data.clone() };
    std::fs::create_dir_all(&args.out)?;
    let input = super::data::Input { files, window: None, location: None, lenient: false };
    super::data::inspect(&input, false)?;
    let status = super::torch_process(["doctor"])?.status()?;
    anyhow::ensure!(status.success(), "pmp-torch doctor failed");
    Ok(())
}
