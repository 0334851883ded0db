//! `temu sim`: the simulator into a new archive.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use temu_archive::{ArchiveWriter, WriterOptions};
use temu_schemas::keys::RobotId;
use temu_sim::{EventSeq, LabelStats, SimConfig, Simulator};

#[derive(Args, Debug)]
pub struct SimArgs {
    /// Episodes per robot (PoseIt has 1,840 grasps).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub episodes: u64,
    /// Seed: the same seed and config give byte-identical archives.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder; must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of robots, named r0, r1, …; each has its own random streams.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=1024))]
    pub robots: u64,
    /// Simulator config (TOML or JSON); unset fields keep their defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Store image frames as JPEG at this quality (1..=100) instead of raw
    /// pixels, as `temu ingest --jpeg-quality` publishes them.
    #[arg(long, value_name = "QUALITY", value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg_quality: Option<u8>,
}

/// Reads a simulator config file; errors name the file and the field.
pub fn load_config(path: &Path) -> Result<SimConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
    let cfg: SimConfig = if path.extension().is_some_and(|e| e == "json") {
        serde_json::from_str(&text).with_context(|| format!("{}: invalid simulator config", path.display()))?
    } else {
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: invalid simulator config: {e}", path.display()))?
    };
    cfg.validate().with_context(|| format!("{}", path.display()))?;
    Ok(cfg)
}

pub fn robot_id(i: u64) -> RobotId {
    RobotId::new(format!("r{i}")).expect("r<digits> is a valid robot id")
}

pub fn run(args: SimArgs) -> Result<()> {
    let cfg = match &args.config {
        Some(p) => load_config(p)?,
        None => SimConfig::default(),
    };
    cfg.validate()?;
    let source = serde_json::json!({
        "kind": "sim",
        "seed": args.seed,
        "robots": args.robots,
        "episodes_per_robot": args.episodes,
        "jpeg_quality": args.jpeg_quality,
        "config": cfg,
    });
    let mut writer = ArchiveWriter::create(&args.out, WriterOptions::default(), source)?;
    let total = args.episodes * args.robots;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{spinner} simulating [{bar:40}] {pos}/{len} episodes ({per_sec}, eta {eta})")
            .expect("static template")
            .progress_chars("=> "),
    );
    let started = Instant::now();
    let mut records = Vec::new();
    for r in 0..args.robots {
        let robot = robot_id(r);
        let sim = Simulator::new(cfg.clone(), args.seed, r)?;
        let plans: Vec<_> = sim.plans().take(args.episodes as usize).collect();
        let mut seq = EventSeq::default();
        // Generate in parallel, a chunk at a time (bounded memory), write in order.
        for chunk in plans.chunks(4 * rayon::current_num_threads().max(1)) {
            let mut episodes: Vec<_> = chunk
                .par_iter()
                .map(|p| {
                    let mut ep = sim.generate(p);
                    if let Some(q) = args.jpeg_quality {
                        ep.messages.par_iter_mut().for_each(|m| temu_window::image::encode_message(m, q));
                    }
                    ep
                })
                .collect();
            for ep in &mut episodes {
                seq.assign(ep);
                for m in ep.messages.drain(..) {
                    writer.write(&robot, m)?;
                }
                records.push(ep.record.clone());
                writer.add_episode(&robot, ep.record.clone());
                bar.inc(1);
            }
        }
    }
    let payload = writer.payload_bytes();
    let manifest = writer.finish()?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let stats = LabelStats::of(&records);
    if stats.labelled() == 0 {
        bail!("no episode reached the stability phase: check the physics config");
    }
    let messages: u64 = manifest.robots.values().flat_map(|r| r.streams.values()).map(|c| c.messages).sum();
    println!("wrote {} ({} robots × {} episodes, {} messages, {:.1} MB payload) in {:.1} s", args.out.display(), args.robots, args.episodes, messages, payload as f64 / 1e6, secs);
    print_label_stats(&stats);
    Ok(())
}

pub fn print_label_stats(s: &LabelStats) {
    let l = s.labelled().max(1) as f64;
    println!(
        "stability labels: pass {} ({:.1} %), slip {} ({:.1} %), drop {} ({:.1} %); {} of {} episodes lost the object before the shake (unlabelled)",
        s.stability_pass,
        100.0 * s.stability_pass as f64 / l,
        s.stability_slip,
        100.0 * s.stability_slip as f64 / l,
        s.stability_drop,
        100.0 * s.stability_drop as f64 / l,
        s.failed_before_stability,
        s.episodes
    );
    if s.oracle_accuracy.is_finite() {
        println!("oracle accuracy (P(unstable | hidden physics) ≥ 0.5): {:.1} %", 100.0 * s.oracle_accuracy);
    }
    if s.observable_oracle_accuracy.is_finite() {
        println!(
            "observable oracle accuracy (friction and actual grip force redrawn from their priors): {:.1} %",
            100.0 * s.observable_oracle_accuracy
        );
    }
}
