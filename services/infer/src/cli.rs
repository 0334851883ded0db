//! `temu infer`, `temu alerts`, `temu model …` / `temu-infer`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use temu_runtime::cli::{run_service, ConfigArg, ReportArgs, ZenohArgs};
use temu_runtime::config::load_or_default;
use temu_runtime::{zerr, ServiceContext, Shutdown};
use temu_schemas::inference::{SlipAlert, SlippingAlert};
use temu_schemas::keys::{self, RobotId, Topic};

use crate::{InferConfig, ReloadReply};

#[derive(Debug, clap::Args)]
pub struct InferArgs {
    #[command(flatten)]
    pub config: ConfigArg,
    /// ONNX model (default: models/default/temu-default.onnx).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// libonnxruntime.so.1.31.x (default: beside the binary, or the project's .venv).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
    /// Robot to serve (repeatable; default: every robot).
    #[arg(long = "robot", value_name = "ID")]
    pub robots: Vec<RobotId>,
    /// Alert threshold on p_slip (every robot, with or without episode events; for a slip-onset model, of its
    /// `slipping` alerts).
    #[arg(long)]
    pub threshold: Option<f32>,
    /// Consecutive windows at or above the threshold before an alert (every robot, with or without events).
    #[arg(long)]
    pub consecutive: Option<u32>,
    /// Start without the windowing service's spec answer (windows are still checked).
    #[arg(long)]
    pub no_require_spec: bool,
    /// ONNX Runtime intra-op threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Windows queued per robot before that robot's oldest is dropped.
    #[arg(long)]
    pub queue: Option<usize>,
    /// Forget a robot after this many seconds without a window (default 300).
    #[arg(long, value_name = "SECONDS")]
    pub idle_evict_s: Option<f64>,
    #[command(flatten)]
    pub report: ReportArgs,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

impl InferArgs {
    pub fn to_config(&self) -> Result<InferConfig> {
        let mut cfg: InferConfig = load_or_default(self.config.config.as_deref())?;
        cfg.zenoh.apply(&self.zenoh.overrides());
        self.report.apply(&mut cfg.prometheus, &mut cfg.summary);
        if let Some(m) = &self.model {
            cfg.model = m.clone();
        }
        if self.ort_lib.is_some() {
            cfg.ort_library = self.ort_lib.clone();
        }
        if !self.robots.is_empty() {
            cfg.robots = self.robots.clone();
        }
        if let Some(t) = self.threshold {
            cfg.alert.threshold = t;
            cfg.alert_without_events.0.threshold = t;
            cfg.slipping.threshold = Some(t);
        }
        if let Some(k) = self.consecutive {
            cfg.alert.consecutive = k;
            cfg.alert_without_events.0.consecutive = k;
        }
        if self.no_require_spec {
            cfg.require_spec = false;
        }
        if let Some(t) = self.threads {
            cfg.threads = t;
        }
        if let Some(q) = self.queue {
            cfg.queue = q;
        }
        if let Some(s) = self.idle_evict_s {
            cfg.idle_evict_s = s;
        }
        cfg.validate()?;
        if !cfg.model.is_file() {
            bail!("model {} does not exist (pass --model, or run from the repository root for the shipped default)", cfg.model.display());
        }
        Ok(cfg)
    }
}

pub fn main(args: InferArgs) -> Result<()> {
    let cfg = args.to_config()?;
    let s = run_service(crate::SERVICE, &cfg.zenoh.clone(), args.zenoh.instance.as_deref(), |ctx| async move {
        let r = crate::run(cfg, &ctx).await;
        (ctx, r)
    })?;
    println!(
        "inferred {} windows in {} batches: {} predictions ({} degraded), {} alerts; {} dropped by the full queue, {} refused; \
         {} reloads ({} rejected); serving {}",
        s.windows, s.batches, s.predictions, s.degraded_predictions, s.alerts, s.queue_dropped, s.refused, s.reloads, s.reloads_rejected, s.model
    );
    println!(
        "queue drops by robot {:?}; {} stream restarts; {} robots forgotten idle; {} puts failed; {} windows out of order",
        s.queue_dropped_by_robot, s.stream_restarts, s.evicted, s.put_failed, s.out_of_order
    );
    Ok(())
}

/// `temu alerts`: prints slip alerts and the slip-onset model's slipping
/// alerts live (`alert/slip` and `alert/slipping`).
#[derive(Debug, clap::Args)]
pub struct AlertsArgs {
    /// Robot to watch (repeatable; default: every robot).
    #[arg(long = "robot", value_name = "ID")]
    pub robots: Vec<RobotId>,
    /// Print each alert's JSON as received.
    #[arg(long)]
    pub json: bool,
    /// Exit after this many alerts.
    #[arg(long)]
    pub count: Option<u64>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

pub fn alerts_main(args: AlertsArgs) -> Result<()> {
    let mut zenoh = temu_runtime::ZenohConfig::default();
    zenoh.apply(&args.zenoh.overrides());
    let mut selectors = keys::topic_selectors(&args.robots, Topic::SlipAlert);
    selectors.extend(keys::topic_selectors(&args.robots, Topic::SlippingAlert));
    run_service("alerts", &zenoh, args.zenoh.instance.as_deref(), |ctx| async move {
        let r = print_alerts(&ctx, &selectors, args.json, args.count).await;
        (ctx, r)
    })
}

async fn print_alerts(ctx: &ServiceContext, selectors: &[String], json: bool, count: Option<u64>) -> Result<()> {
    let (mut rx, subs) = temu_runtime::subscribe_all(&ctx.session, selectors, 1024).await?;
    let mut shutdown: Shutdown = ctx.shutdown.clone();
    let mut n = 0u64;
    use std::io::Write;
    loop {
        let (key, payload) = tokio::select! {
            _ = shutdown.wait() => break,
            m = rx.recv() => match m { Some(m) => m, None => break },
        };
        let slipping = keys::parse(&key).is_ok_and(|(_, t)| t == Topic::SlippingAlert);
        let line = if json {
            String::from_utf8_lossy(&payload).into_owned()
        } else if slipping {
            match SlippingAlert::from_json(&payload) {
                Ok(a) => format_slipping(&a),
                Err(e) => format!("{key}: unreadable slipping alert: {e}"),
            }
        } else {
            match SlipAlert::from_json(&payload) {
                Ok(a) => format_alert(&a),
                Err(e) => format!("{key}: unreadable alert: {e}"),
            }
        };
        let mut out = std::io::stdout().lock();
        writeln!(out, "{line}")?;
        out.flush()?;
        n += 1;
        if count.is_some_and(|c| n >= c) {
            break;
        }
    }
    subs.stop();
    Ok(())
}

/// One line per alert, as `temu alerts` and the demo print it.
pub fn format_alert(a: &SlipAlert) -> String {
    let episode = a.episode.map_or("-".to_string(), |e| e.to_string());
    let degraded = if a.degraded.is_empty() { String::new() } else { format!("  DEGRADED: {}", a.degraded.join(",")) };
    let latency = a.latency_ms.map_or("?".to_string(), |l| format!("{l:.1} ms"));
    format!(
        "SLIP ALERT  robot {:<6} episode {:<5} t={:>8.2} s  p_slip {:.3} (≥ {:.2} × {})  latency {latency}{degraded}",
        a.robot,
        episode,
        a.window_end_ns as f64 / 1e9,
        a.p_slip,
        a.threshold,
        a.consecutive
    )
}

/// One line per slipping alert (the slip-onset model), as `temu alerts` and the demo print it.
pub fn format_slipping(a: &SlippingAlert) -> String {
    let episode = a.episode.map_or("-".to_string(), |e| e.to_string());
    let degraded = if a.degraded.is_empty() { String::new() } else { format!("  DEGRADED: {}", a.degraded.join(",")) };
    let latency = a.latency_ms.map_or("?".to_string(), |l| format!("{l:.1} ms"));
    format!(
        "SLIPPING    robot {:<6} episode {:<5} t={:>8.3} s  p_slipping {:.3} (≥ {:.2}, frame)  latency {latency}{degraded}",
        a.robot,
        episode,
        a.frame_stamp_ns as f64 / 1e9,
        a.p_slipping,
        a.threshold,
    )
}

/// `temu model …`.
#[derive(Debug, clap::Subcommand)]
pub enum ModelCommand {
    /// Print a model's metadata (id, spec id, modalities, shapes, test metrics).
    Info {
        model: PathBuf,
        #[arg(long)]
        ort_lib: Option<PathBuf>,
    },
    /// Print the window spec a model was trained on (JSON), for `temu window --spec`.
    Spec {
        model: PathBuf,
        #[arg(long)]
        ort_lib: Option<PathBuf>,
    },
    /// Ask running inference services to reload their model (validated first; a bad one is rejected).
    Reload {
        /// Model path as the service sees it (default: the one it was started with).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Only this instance (default: every instance).
        #[arg(long)]
        instance: Option<String>,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

pub fn model_main(cmd: ModelCommand) -> Result<()> {
    match cmd {
        ModelCommand::Info { model, ort_lib } => {
            crate::ortlib::init(ort_lib.as_deref())?;
            let m = crate::model::Model::load(&model, 1)?;
            let i = &m.info;
            println!("model      {}", i.id);
            println!("file       {}", i.path.display());
            println!("spec       {}", i.spec_id);
            println!("task       {} (windows on {}, alerts on {})", i.task, i.task.window_topic(), i.task.alert_topic());
            if let Some(t) = i.alert_threshold {
                println!("threshold  {t}");
            }
            println!("modalities {}", i.modalities.join(", "));
            for (k, s) in &i.input_shapes {
                println!("input      {k} {s:?}");
            }
            println!("onnxruntime {}", crate::ortlib::loaded_path().map(|p| p.display().to_string()).unwrap_or_default());
            Ok(())
        }
        ModelCommand::Spec { model, ort_lib } => {
            crate::ortlib::init(ort_lib.as_deref())?;
            let m = crate::model::Model::load(&model, 1)?;
            println!("{}", m.info.spec.to_json());
            Ok(())
        }
        ModelCommand::Reload { model, instance, zenoh: zargs } => {
            let mut zenoh = temu_runtime::ZenohConfig::default();
            zenoh.apply(&zargs.overrides());
            let key = match &instance {
                Some(i) => keys::control_key(crate::SERVICE, i, "reload"),
                None => keys::control_selector(crate::SERVICE, "reload"),
            }
            .map_err(|e| anyhow!("{e}"))?;
            let payload = model.map(|p| p.display().to_string()).unwrap_or_default();
            let replies = run_service("model-reload", &zenoh, zargs.instance.as_deref(), |ctx| async move {
                let r = reload_query(&ctx, &key, &payload, Duration::from_secs(30)).await;
                (ctx, r)
            })?;
            if replies.is_empty() {
                bail!("no inference service answered");
            }
            let mut failed = false;
            for (key, r) in replies {
                match r.error {
                    None => println!("{key}: serving {}", r.model),
                    Some(e) => {
                        failed = true;
                        println!("{key}: {e} (serving {})", r.model)
                    }
                }
            }
            if failed {
                bail!("a reload was rejected");
            }
            Ok(())
        }
    }
}

/// Sends a reload query; every instance's answer.
pub async fn reload_query(ctx: &ServiceContext, key: &str, model: &str, timeout: Duration) -> Result<Vec<(String, ReloadReply)>> {
    let replies = ctx.session.get(key).payload(model.to_owned()).timeout(timeout).await.map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let sample = reply.result().map_err(|e| anyhow!("reload query failed: {:?}", e.payload().to_bytes()))?;
        let r: ReloadReply = serde_json::from_slice(&sample.payload().to_bytes()).context("reload reply")?;
        out.push((sample.key_expr().to_string(), r));
    }
    Ok(out)
}
