//! `temu replay` / `temu-replay`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, Result};
use temu_runtime::cli::{run_service, ConfigArg, ZenohArgs};
use temu_runtime::config::load_or_default;
use temu_runtime::qos::QosProfile;
use temu_schemas::keys::RobotId;
use temu_schemas::Stream;

use crate::ReplayConfig;

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// Archive folder to replay.
    pub archive: Option<PathBuf>,
    #[command(flatten)]
    pub config: ConfigArg,
    /// Speed factor (1 = recorded timing).
    #[arg(long)]
    pub rate: Option<f64>,
    /// As fast as possible.
    #[arg(long)]
    pub fast: bool,
    /// Start over at the end until stopped.
    #[arg(long = "loop")]
    pub looped: bool,
    /// Skip the first SECONDS of the archive.
    #[arg(long, value_name = "SECONDS")]
    pub start: Option<f64>,
    /// Replay only SECONDS of archive time.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Stream to replay (repeatable; default all): tactile, rgb, side_cam, top_cam, ft, gripper, joints, events.
    #[arg(long = "stream", value_name = "NAME", value_parser = parse_stream)]
    pub streams: Vec<Stream>,
    /// Robot to replay (repeatable; default all).
    #[arg(long = "robot", value_name = "ID")]
    pub robots: Vec<RobotId>,
    /// Publish archive robot FROM as TO (repeatable), e.g. r1=r7.
    #[arg(long = "remap", value_name = "FROM=TO", value_parser = parse_remap)]
    pub remap: Vec<(RobotId, RobotId)>,
    /// QoS profile: lossless (default) or realtime.
    #[arg(long, value_parser = crate::cli::parse_qos)]
    pub qos: Option<QosProfile>,
    /// Wait up to SECONDS for subscribers before the first message.
    #[arg(long, value_name = "SECONDS")]
    pub await_subscribers: Option<f64>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub fn parse_stream(s: &str) -> Result<Stream, String> {
    Stream::from_name(s).ok_or_else(|| {
        format!("unknown stream `{s}` (one of {})", Stream::ALL.map(|s| s.name()).join(", "))
    })
}

fn parse_remap(s: &str) -> Result<(RobotId, RobotId), String> {
    let (a, b) = s.split_once('=').ok_or_else(|| format!("`{s}`: expected FROM=TO, e.g. r1=r7"))?;
    let a = RobotId::new(a).map_err(|e| e.to_string())?;
    let b = RobotId::new(b).map_err(|e| e.to_string())?;
    Ok((a, b))
}

pub fn parse_qos(s: &str) -> Result<QosProfile, String> {
    QosProfile::ALL.into_iter().find(|q| q.name() == s).ok_or_else(|| {
        let names: Vec<&str> = QosProfile::ALL.iter().map(|q| q.name()).collect();
        format!("unknown QoS profile `{s}` ({})", names.join(" or "))
    })
}

impl ReplayArgs {
    pub fn to_config(&self) -> Result<ReplayConfig> {
        let mut cfg: ReplayConfig = load_or_default(self.config.config.as_deref())?;
        cfg.zenoh.apply(&self.zenoh.overrides());
        if let Some(a) = &self.archive {
            cfg.archive = a.clone();
        }
        if cfg.archive.as_os_str().is_empty() {
            return Err(anyhow!("replay: give the archive folder (temu replay DIR, or `archive` in the config)"));
        }
        if let Some(r) = self.rate {
            cfg.rate = r;
        }
        cfg.fast |= self.fast;
        cfg.looped |= self.looped;
        if let Some(s) = self.start {
            cfg.start_s = s;
        }
        if let Some(d) = self.duration {
            cfg.duration_s = Some(d);
        }
        if !self.streams.is_empty() {
            cfg.streams = self.streams.clone();
        }
        if !self.robots.is_empty() {
            cfg.robots = self.robots.clone();
        }
        cfg.remap.extend(self.remap.iter().cloned());
        if let Some(q) = self.qos {
            cfg.qos = q;
        }
        if let Some(w) = self.await_subscribers {
            cfg.await_subscribers_s = w;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Grace period after the last put before the session closes, so queued
/// messages leave the process.
pub const LINGER: Duration = Duration::from_millis(300);

pub fn main(args: ReplayArgs) -> Result<()> {
    let cfg = args.to_config()?;
    let summary = run_service(crate::SERVICE, &cfg.zenoh.clone(), args.zenoh.instance.as_deref(), |ctx| async move {
        let r = crate::run(cfg, &ctx).await;
        tokio::time::sleep(LINGER).await;
        (ctx, r)
    })?;
    println!(
        "replayed {} messages ({:.1} MB payload, {:.1} s of archive time) in {:.2} s: {:.1}x real time; {} passes; {} publish errors",
        summary.messages,
        summary.payload_bytes as f64 / 1e6,
        summary.archive_span_s,
        summary.wall_s,
        if summary.wall_s > 0.0 { summary.archive_span_s * summary.passes.max(1) as f64 / summary.wall_s } else { 0.0 },
        summary.passes,
        summary.publish_errors
    );
    Ok(())
}
