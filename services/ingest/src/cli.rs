//! `temu ingest` / `temu-ingest`.

use std::path::PathBuf;

use anyhow::Result;
use temu_replay::cli::parse_qos;
use temu_runtime::cli::{run_service, ConfigArg, ReportArgs, ZenohArgs};
use temu_runtime::config::load_or_default;
use temu_runtime::qos::QosProfile;

use crate::{IngestConfig, SourceKind};

#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    #[command(flatten)]
    pub config: ConfigArg,
    /// Source: sim (the embedded simulator), replay (an archive), poseit (an
    /// archive made by `temu import poseit`, streamed with its recorded timing),
    /// or ros2 (ROS 2 topics on Zenoh, by the `[ros2]` topic map of --config).
    #[arg(long, value_parser = parse_source)]
    pub source: Option<SourceKind>,
    /// Simulated robots r0, r1, …
    #[arg(long)]
    pub robots: Option<u64>,
    /// Index of the first simulated robot (robots r<first>, r<first+1>, …): one ingest per robot host.
    #[arg(long, value_name = "N")]
    pub first_robot: Option<u64>,
    /// Simulator seed (the same seed as `temu sim` gives the same messages).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Episodes per robot, then stop (default: run until stopped).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Speed factor (1 = real time).
    #[arg(long)]
    pub rate: Option<f64>,
    /// As fast as possible.
    #[arg(long)]
    pub fast: bool,
    /// Simulator config (TOML or JSON, as `temu sim --config`).
    #[arg(long)]
    pub sim_config: Option<PathBuf>,
    /// Archive to stream with `--source replay`.
    #[arg(long)]
    pub archive: Option<PathBuf>,
    /// QoS profile: realtime (default for sim) or lossless.
    #[arg(long, value_parser = parse_qos)]
    pub qos: Option<QosProfile>,
    /// Wait up to SECONDS for subscribers before the first message.
    #[arg(long, value_name = "SECONDS")]
    pub await_subscribers: Option<f64>,
    /// Fault injection (sim source): leave a stream out over a span of sensor
    /// seconds, STREAM@FROM[-TO] (repeatable), e.g. tactile@20-40.
    #[arg(long, value_name = "STREAM@FROM[-TO]", value_parser = crate::MuteRule::parse)]
    pub mute: Vec<crate::MuteRule>,
    /// Publish raw image frames as JPEG at this quality (1..=100; sim and
    /// ros2 sources).
    #[arg(long, value_name = "QUALITY")]
    pub jpeg_quality: Option<u8>,
    #[command(flatten)]
    pub report: ReportArgs,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

fn parse_source(s: &str) -> Result<SourceKind, String> {
    match s {
        "sim" => Ok(SourceKind::Sim),
        // An imported PoseIt archive is an archive: streaming it is a replay.
        "replay" | "poseit" => Ok(SourceKind::Replay),
        "ros2" => Ok(SourceKind::Ros2),
        _ => Err(format!("unknown source `{s}` (sim, replay, poseit or ros2)")),
    }
}

/// Reads a simulator config file (TOML, or JSON by extension).
pub fn load_sim_config(path: &std::path::Path) -> Result<temu_sim::SimConfig> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let cfg: temu_sim::SimConfig = if path.extension().is_some_and(|e| e == "json") {
        serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: invalid simulator config: {e}", path.display()))?
    } else {
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: invalid simulator config: {e}", path.display()))?
    };
    cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(cfg)
}

impl IngestArgs {
    pub fn to_config(&self) -> Result<IngestConfig> {
        let mut cfg: IngestConfig = load_or_default(self.config.config.as_deref())?;
        cfg.zenoh.apply(&self.zenoh.overrides());
        self.report.apply(&mut cfg.prometheus, &mut cfg.summary);
        if let Some(s) = self.source {
            cfg.source = s;
        }
        if let Some(r) = self.robots {
            cfg.sim.robots = r;
        }
        if let Some(s) = self.seed {
            cfg.sim.seed = s;
        }
        if let Some(f) = self.first_robot {
            cfg.sim.first_robot = f;
        }
        if let Some(e) = self.episodes {
            cfg.sim.episodes = Some(e);
        }
        if let Some(r) = self.rate {
            cfg.sim.rate = r;
            cfg.replay.rate = r;
        }
        if self.fast {
            cfg.sim.fast = true;
            cfg.replay.fast = true;
        }
        if let Some(p) = &self.sim_config {
            cfg.sim.sim = load_sim_config(p)?;
        }
        if let Some(a) = &self.archive {
            cfg.replay.archive = a.clone();
            if self.source.is_none() {
                cfg.source = SourceKind::Replay;
            }
        }
        if let Some(q) = self.qos {
            cfg.qos = q;
            cfg.replay.qos = q;
        }
        if let Some(w) = self.await_subscribers {
            cfg.sim.await_subscribers_s = w;
            cfg.replay.await_subscribers_s = w;
        }
        if !self.mute.is_empty() {
            cfg.sim.mute = self.mute.clone();
        }
        if let Some(q) = self.jpeg_quality {
            cfg.jpeg_quality = Some(q);
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

pub fn main(args: IngestArgs) -> Result<()> {
    let cfg = args.to_config()?;
    let summary = run_service(crate::SERVICE, &cfg.zenoh.clone(), args.zenoh.instance.as_deref(), |ctx| async move {
        let r = crate::run(cfg, &ctx).await;
        tokio::time::sleep(temu_replay::cli::LINGER).await;
        (ctx, r)
    })?;
    println!(
        "published {} messages ({:.1} MB payload, {} episodes) in {:.2} s; {} publish errors; {} muted",
        summary.messages,
        summary.payload_bytes as f64 / 1e6,
        summary.episodes,
        summary.wall_s,
        summary.publish_errors,
        summary.muted
    );
    if let Some(r) = &summary.ros2 {
        print!("{}", temu_ros2::convert::report_lines(r, "published"));
    }
    Ok(())
}
