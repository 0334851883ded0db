//! `temu window` / `temu-windower`.

use std::path::PathBuf;

use anyhow::Result;
use temu_runtime::cli::{run_service, ConfigArg, ReportArgs, ZenohArgs};
use temu_runtime::config::load_or_default;
use temu_schemas::keys::{RobotId, Task};

fn parse_task(s: &str) -> Result<Task, String> {
    Task::from_name(s).ok_or_else(|| format!("{s:?} is not a task: predictive or onset"))
}

use crate::WindowerConfig;

#[derive(Debug, clap::Args)]
pub struct WindowArgs {
    #[command(flatten)]
    pub config: ConfigArg,
    /// Window spec (JSON); default: the seeds' spec.
    #[arg(long)]
    pub spec: Option<PathBuf>,
    /// Robot to window (repeatable; default: every robot seen).
    #[arg(long = "robot", value_name = "ID")]
    pub robots: Vec<RobotId>,
    /// Evict a robot after this many seconds without a sample (default 300).
    #[arg(long, value_name = "SECONDS")]
    pub idle_evict_s: Option<f64>,
    /// The model task the windows are for (`predictive`: `window`; `onset`:
    /// `window/onset`, for a slip-onset model's spec).
    #[arg(long, value_parser = parse_task)]
    pub task: Option<Task>,
    /// Send windows from the heap, not from Zenoh shared memory.
    #[arg(long)]
    pub no_shm: bool,
    /// Shared-memory pool size, MiB (default 0: room for 256 windows of the spec).
    #[arg(long, value_name = "MIB")]
    pub shm_pool_mb: Option<u64>,
    #[command(flatten)]
    pub report: ReportArgs,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

impl WindowArgs {
    pub fn to_config(&self) -> Result<WindowerConfig> {
        let mut cfg: WindowerConfig = load_or_default(self.config.config.as_deref())?;
        cfg.zenoh.apply(&self.zenoh.overrides());
        self.report.apply(&mut cfg.prometheus, &mut cfg.summary);
        if let Some(s) = &self.spec {
            cfg.spec = Some(s.clone());
        }
        if !self.robots.is_empty() {
            cfg.robots = self.robots.clone();
        }
        if let Some(s) = self.idle_evict_s {
            cfg.idle_evict_s = s;
        }
        if let Some(t) = self.task {
            cfg.task = t;
        }
        if self.no_shm {
            cfg.shm = false;
        }
        if let Some(mb) = self.shm_pool_mb {
            cfg.shm_pool_mb = mb;
        }
        cfg.validate()?;
        cfg.load_spec()?;
        Ok(cfg)
    }
}

pub fn main(args: WindowArgs) -> Result<()> {
    let cfg = args.to_config()?;
    let summary = run_service(crate::SERVICE, &cfg.zenoh.clone(), args.zenoh.instance.as_deref(), |ctx| async move {
        let r = crate::run(cfg, &ctx).await;
        (ctx, r)
    })?;
    println!(
        "windowed {} samples of {} robots into {} windows; {} inputs dropped; {} clock resets, {} samples refused as ahead, {} samples after their window (after_emit), {} robots evicted idle, {} puts failed; input dropped (lane full) {:?}; {} windows of {} bytes from shared memory, {} from the heap",
        summary.samples,
        summary.robots,
        summary.windows,
        summary.dropped,
        summary.clock_resets,
        summary.ahead,
        summary.after_emit,
        summary.evicted,
        summary.put_failed,
        summary.input_dropped,
        summary.shm_windows,
        summary.window_bytes,
        summary.shm_fallbacks
    );
    Ok(())
}
