//! `temu dataset …`

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Subcommand;
use indicatif::{ProgressBar, ProgressStyle};
use temu_dataset::{build, load_spec, BuildOptions};
use temu_schemas::window::WindowSpec;

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Build a training dataset: per episode the window ending where the
    /// stability phase starts, labelled with the stability outcome.
    Build {
        /// Source archive.
        #[arg(long)]
        archive: PathBuf,
        /// Window spec (JSON); default: the seeds' spec. Without normalisation
        /// statistics, they are computed on the training split.
        #[arg(long)]
        spec: Option<PathBuf>,
        /// Output folder (must not exist or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the split assignments.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also sliding windows on the hop grid over whole episodes (for a
        /// spec with `ends: frames`, at the frames).
        #[arg(long)]
        sliding: bool,
        /// Keep one sliding window in N (each robot's, in end order): a
        /// smaller training set from a one-frame hop without changing the
        /// spec the model is served with.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        stride: u32,
        /// With --stride: keep every sliding window whose last instant is
        /// within this many ms of its episode's slip onset (ground truth).
        #[arg(long, value_name = "MS", default_value_t = 0)]
        dense_near_onset_ms: u32,
        /// Add the columns `slipping` and `since_slip_ns`: the archive's slip
        /// ground truth at each window's end (the simulator's `slip_state`
        /// events; null where the archive has none), for the slip-onset task.
        #[arg(long)]
        slip_state: bool,
        /// How windows are stored: `frames` (each prepared frame once, windows
        /// as frame indices; dataset version 2) or `rows` (every window as the
        /// model's f32 tensors; version 1). README "The dataset builder".
        #[arg(long, default_value = "frames")]
        layout: temu_dataset::Layout,
        /// Worker threads (0: one per core); the output does not depend on it.
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Episodes per unit of parallel work (0: 32).
        #[arg(long, default_value_t = 0)]
        chunk_episodes: usize,
    },
    /// Print the default (seeds') window spec as JSON.
    DefaultSpec,
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::DefaultSpec => {
            println!("{}", WindowSpec::seeds_default().to_json());
            Ok(())
        }
        DatasetCommand::Build {
            archive,
            spec,
            out,
            seed,
            sliding,
            stride,
            dense_near_onset_ms,
            slip_state,
            layout,
            threads,
            chunk_episodes,
        } => {
            let spec = match spec {
                Some(p) => load_spec(&p)?,
                None => WindowSpec::seeds_default(),
            };
            let bar = ProgressBar::new(0).with_style(
                ProgressStyle::with_template("{spinner} windows [{bar:40}] {pos}/{len} episodes ({per_sec}, eta {eta})")
                    .expect("static template")
                    .progress_chars("=> "),
            );
            let t = Instant::now();
            let opts = BuildOptions {
                seed,
                sliding,
                stride,
                dense_near_onset_ns: i64::from(dense_near_onset_ms) * 1_000_000,
                slip_state,
                layout,
                threads,
                chunk_episodes,
                ..BuildOptions::new(archive, spec, out.clone())
            };
            let s = build(&opts, |done, total| {
                bar.set_length(total);
                bar.set_position(done);
            })?;
            bar.finish_and_clear();
            let secs = t.elapsed().as_secs_f64();
            println!(
                "wrote {}: {} windows ({} decision, {} sliding) from {} labelled episodes ({} unstable), {} excluded (no stability label); spec {}; {:.1} s, {:.0} windows/s",
                out.display(),
                s.windows,
                s.decision_windows,
                s.sliding_windows,
                s.episodes_labelled,
                s.unstable,
                s.episodes_excluded,
                s.spec_id,
                secs,
                s.windows as f64 / secs.max(1e-9)
            );
            Ok(())
        }
    }
}
