//! `temu metrics` / `temu-metrics`.

use std::path::PathBuf;

use anyhow::Result;
use temu_runtime::cli::{run_service, ConfigArg, ZenohArgs};
use temu_runtime::config::load_or_default;
use temu_schemas::keys::RobotId;

use crate::MetricsConfig;

#[derive(Debug, clap::Args)]
pub struct MetricsArgs {
    #[command(flatten)]
    pub config: ConfigArg,
    /// Robot to score (repeatable; default: every robot).
    #[arg(long = "robot", value_name = "ID")]
    pub robots: Vec<RobotId>,
    /// Rerun recording file (default temu-metrics.rrd).
    #[arg(long)]
    pub rrd: Option<PathBuf>,
    /// No Rerun output at all.
    #[arg(long, conflicts_with_all = ["rrd", "rerun_connect", "rerun_serve"])]
    pub no_rerun: bool,
    /// Host a Rerun web viewer at HOST:PORT (default 127.0.0.1:9090) instead of writing a file; the data
    /// goes over gRPC on --rerun-grpc-port.
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:9090", value_name = "HOST:PORT", conflicts_with = "rerun_connect")]
    pub rerun_serve: Option<String>,
    /// The gRPC port the hosted web viewer reads from (default 9876).
    #[arg(long, value_name = "PORT")]
    pub rerun_grpc_port: Option<u16>,
    /// Start a new Rerun file (NAME.1.rrd, NAME.2.rrd, …) once the current one has this many MiB
    /// (default 128; 0 = never: the file's in-memory index then grows with it).
    #[arg(long, value_name = "MIB")]
    pub rrd_rotate_mb: Option<u64>,
    /// … or is this many seconds old.
    #[arg(long, value_name = "SECONDS")]
    pub rrd_rotate_s: Option<f64>,
    /// Batch the Rerun file's data for this many seconds per chunk (default 10).
    #[arg(long, value_name = "SECONDS")]
    pub rrd_flush_s: Option<f64>,
    /// Stream to a live Rerun viewer instead of a file (default URL rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, num_args = 0..=1, default_missing_value = "rerun+http://127.0.0.1:9876/proxy", value_name = "URL")]
    pub rerun_connect: Option<String>,
    /// Prometheus endpoint, host:port (default 127.0.0.1:9464; port 0 = any free port).
    #[arg(long, value_name = "ADDR")]
    pub prometheus: Option<String>,
    /// No Prometheus endpoint.
    #[arg(long, conflicts_with = "prometheus")]
    pub no_prometheus: bool,
    /// Write the summary JSON here at shutdown.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Write every finalised episode here, one JSON object per line.
    #[arg(long, value_name = "FILE")]
    pub episodes: Option<PathBuf>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

impl MetricsArgs {
    pub fn to_config(&self) -> Result<MetricsConfig> {
        let mut cfg: MetricsConfig = load_or_default(self.config.config.as_deref())?;
        cfg.zenoh.apply(&self.zenoh.overrides());
        if !self.robots.is_empty() {
            cfg.robots = self.robots.clone();
        }
        if let Some(r) = &self.rrd {
            cfg.rrd = Some(r.clone());
        }
        if self.no_rerun {
            cfg.rrd = None;
            cfg.rerun_connect = None;
            cfg.rerun_serve = None;
        }
        if self.rerun_connect.is_some() {
            cfg.rerun_connect = self.rerun_connect.clone();
        }
        if self.rerun_serve.is_some() {
            cfg.rerun_serve = self.rerun_serve.clone();
        }
        if let Some(p) = self.rerun_grpc_port {
            cfg.rerun_grpc_port = p;
        }
        if let Some(m) = self.rrd_rotate_mb {
            cfg.rrd_rotate_mb = m;
        }
        if let Some(s) = self.rrd_rotate_s {
            cfg.rrd_rotate_s = s;
        }
        if let Some(s) = self.rrd_flush_s {
            cfg.rrd_flush_s = s;
        }
        if let Some(p) = &self.prometheus {
            cfg.prometheus = Some(p.clone());
        }
        if self.no_prometheus {
            cfg.prometheus = None;
        }
        if self.summary.is_some() {
            cfg.summary = self.summary.clone();
        }
        if self.episodes.is_some() {
            cfg.episodes = self.episodes.clone();
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

pub fn main(args: MetricsArgs) -> Result<()> {
    let cfg = args.to_config()?;
    // Each Rerun file rotation frees the closed file's footer (the index of every chunk in it).
    temu_runtime::malloc::tune_for_long_runs();
    let summary = run_service(crate::SERVICE, &cfg.zenoh.clone(), args.zenoh.instance.as_deref(), |ctx| async move {
        let r = crate::run(cfg, &ctx).await;
        (ctx, r)
    })?;
    println!("{}", crate::format_summary(&summary));
    Ok(())
}
