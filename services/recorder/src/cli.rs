//! `temu record` / `temu-recorder`.

use std::path::PathBuf;

use anyhow::Result;
use temu_runtime::cli::{run_service, ConfigArg, ReportArgs, ZenohArgs};
use temu_runtime::config::load_or_default;

use crate::RecorderConfig;

#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub config: ConfigArg,
    /// Archive folder (created if missing; an existing archive is appended to).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Key expression to record (repeatable); default: every stream of every robot.
    #[arg(long = "key", value_name = "KEYEXPR")]
    pub keys: Vec<String>,
    /// Rotate segments after this many seconds.
    #[arg(long)]
    pub rotate_secs: Option<f64>,
    /// Rotate segments at this many bytes.
    #[arg(long)]
    pub rotate_bytes: Option<u64>,
    #[command(flatten)]
    pub report: ReportArgs,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

impl RecordArgs {
    pub fn to_config(&self) -> Result<RecorderConfig> {
        let mut cfg: RecorderConfig = load_or_default(self.config.config.as_deref())?;
        cfg.zenoh.apply(&self.zenoh.overrides());
        self.report.apply(&mut cfg.prometheus, &mut cfg.summary);
        if let Some(o) = &self.out {
            cfg.out = o.clone();
        }
        if !self.keys.is_empty() {
            cfg.selectors = self.keys.clone();
        }
        if let Some(s) = self.rotate_secs {
            cfg.rotate_secs = s;
        }
        if let Some(b) = self.rotate_bytes {
            cfg.rotate_bytes = b;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Runs the recorder until SIGINT/SIGTERM; prints a summary line.
pub fn main(args: RecordArgs) -> Result<()> {
    let cfg = args.to_config()?;
    // Every rotation converts a burst of logs to Parquet.
    temu_runtime::malloc::tune_for_long_runs();
    let summary = run_service("recorder", &cfg.zenoh.clone(), args.zenoh.instance.as_deref(), |ctx| async move {
        let r = crate::run(cfg, &ctx).await;
        (ctx, r)
    })?;
    println!(
        "recorded {} messages ({:.1} MB payload) in {} segments; {} malformed dropped; {} episodes added",
        summary.messages,
        summary.payload_bytes as f64 / 1e6,
        summary.segments,
        summary.malformed,
        summary.episodes_added
    );
    Ok(())
}
