//! # temu-metrics: the metrics service
//!
//! Subscribes to predictions (`temu/v1/<robot>/prediction`), slip alerts
//! (`…/alert/slip`), episode events with their ground truth
//! (`…/episode/events`) and, for pictures, the tactile stream
//! (`…/sensor/tactile`), of one robot, several or all, and
//!
//! - scores online ([`core`]): accuracy / precision / recall / F1 and the
//!   confusion matrix at the seeds' decision point and over sliding
//!   windows, alert-level confusion per episode, detection lead time, ρ per
//!   modality from the probe heads, latency per stage (windower → window
//!   put → inference received → batch start → batch end → published →
//!   here);
//! - logs to Rerun ([`viz`]): p_slip and probe probabilities per robot on
//!   the sensor-time timeline, alerts, degraded-mode changes, finalised
//!   episodes, tactile frames (rate-limited) — into an `.rrd` file by
//!   default, or live to a viewer (`--rerun-connect`);
//! - serves Prometheus metrics on `GET /metrics` ([`prometheus`], through
//!   [`temu_runtime::report`]);
//! - at shutdown finalises pending episodes, writes the summary JSON and
//!   prints a table ([`format_summary`]).
//!
//! Malformed messages are counted and logged (rate-limited), never fatal.

pub mod cli;
pub mod core;
pub mod prometheus;
pub mod viz;

use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use temu_runtime::{Inbound, Intake, ServiceContext, ZenohConfig};
use temu_schemas::inference::{unix_now_ns, Prediction, SlipAlert, SlippingAlert};
use temu_schemas::keys::{self, RobotId, Topic};
use temu_schemas::{Message, Stream};

use crate::core::{OnsetScores, Scorer, Summary};
use crate::prometheus::Shown;
use temu_runtime::report::Report;

/// The service name (liveliness `temu/v1/@service/metrics/<instance>`).
pub const SERVICE: &str = "metrics";

/// `temu metrics` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricsConfig {
    pub zenoh: ZenohConfig,
    /// Robots to score; empty = every robot.
    pub robots: Vec<RobotId>,
    /// Threshold on p_slip for the decision-point and sliding scores.
    pub decision_threshold: f32,
    /// Rerun recording file; `None` = no file.
    pub rrd: Option<PathBuf>,
    /// Stream to a live Rerun viewer at this URL instead of the file
    /// (e.g. `rerun+http://127.0.0.1:9876/proxy`).
    pub rerun_connect: Option<String>,
    /// Host a Rerun web viewer at this `host:port` instead of writing a file:
    /// the viewer over HTTP, the data over gRPC on `rerun_grpc_port`.
    pub rerun_serve: Option<String>,
    /// The gRPC port of `rerun_serve` (the data the web viewer reads).
    pub rerun_grpc_port: u16,
    /// What `rerun_serve` keeps for viewers that connect late, MB (the oldest
    /// goes first; static data is kept).
    pub rerun_serve_memory_mb: u64,
    /// Start the next Rerun file once this one has this many MiB (0 = never).
    /// An RRD file's footer indexes every chunk written to it and is held in
    /// memory until the file closes, so this bounds the service's memory.
    pub rrd_rotate_mb: u64,
    /// … or is this many seconds old (0 = never).
    pub rrd_rotate_s: f64,
    /// Batch what goes to the Rerun file for this many seconds into one chunk
    /// per entity (the SDK's default, 0.2 s, is for live viewers): fewer,
    /// larger chunks make the file smaller and its in-memory footer shorter.
    pub rrd_flush_s: f64,
    /// Log a tactile frame per robot at most this often, sensor ms (0 = never).
    pub image_every_ms: u64,
    /// Prometheus endpoint address (`host:port`; port 0 = any); `None` = off.
    pub prometheus: Option<String>,
    /// Summary JSON written at shutdown.
    pub summary: Option<PathBuf>,
    /// Every finalised episode as a line of JSON (robot, episode, object,
    /// unstable, decision_p, alerted, lead_time_s, onset_to_alert_ms),
    /// written as it is finalised: what `models/tools/live_vs_offline.py`
    /// compares with the offline scores. `None` = not written.
    pub episodes: Option<PathBuf>,
    pub queue: usize,
    /// An episode with no message for this long (seconds, receive clock) is
    /// finalised as it stands (a real robot never sends ground truth).
    pub episode_timeout_s: f64,
    /// A robot with no message for this long (seconds) is forgotten.
    pub idle_evict_s: f64,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig {
            zenoh: ZenohConfig::default(),
            robots: Vec::new(),
            decision_threshold: 0.5,
            rrd: Some(PathBuf::from("temu-metrics.rrd")),
            rerun_connect: None,
            rerun_serve: None,
            rerun_grpc_port: 9876,
            rerun_serve_memory_mb: 512,
            rrd_rotate_mb: 128,
            rrd_rotate_s: 0.0,
            rrd_flush_s: 10.0,
            image_every_ms: 500,
            prometheus: Some("127.0.0.1:9464".into()),
            summary: None,
            episodes: None,
            queue: 4096,
            episode_timeout_s: 120.0,
            idle_evict_s: 300.0,
        }
    }
}

impl MetricsConfig {
    pub fn validate(&self) -> Result<()> {
        if !(self.decision_threshold > 0.0 && self.decision_threshold < 1.0) {
            anyhow::bail!("invalid metrics config: `decision_threshold` must be in (0, 1)");
        }
        if self.queue == 0 {
            anyhow::bail!("invalid metrics config: `queue` must be positive");
        }
        if self.rerun_connect.is_some() && self.rerun_serve.is_some() {
            anyhow::bail!("invalid metrics config: `rerun_connect` and `rerun_serve` exclude each other");
        }
        if !(self.rrd_flush_s.is_finite() && self.rrd_flush_s > 0.0 && self.rrd_flush_s <= 60.0) {
            anyhow::bail!("invalid metrics config: `rrd_flush_s` must be a number of seconds in (0, 60], got {}", self.rrd_flush_s);
        }
        if !(self.rrd_rotate_s.is_finite() && self.rrd_rotate_s >= 0.0) {
            anyhow::bail!("invalid metrics config: `rrd_rotate_s` must be 0 (never) or a positive number of seconds, got {}", self.rrd_rotate_s);
        }
        for (name, v) in [("episode_timeout_s", self.episode_timeout_s), ("idle_evict_s", self.idle_evict_s)] {
            if !(v.is_finite() && v > 0.0) {
                anyhow::bail!("invalid metrics config: `{name}` must be a positive number of seconds, got {v}");
            }
        }
        Ok(())
    }
}

/// Runs until `ctx.shutdown`; returns the final summary (also written to
/// `cfg.summary`).
pub async fn run(cfg: MetricsConfig, ctx: &ServiceContext) -> Result<Summary> {
    cfg.validate()?;
    let mut viz = viz::Viz::open(&cfg)?;
    let mut episodes = match &cfg.episodes {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        )),
        None => None,
    };
    let mut finalised = |viz: &mut viz::Viz, fin: &crate::core::FinalisedEpisode| -> Result<()> {
        viz.episode(fin);
        if let Some(w) = episodes.as_mut() {
            use std::io::Write;
            serde_json::to_writer(&mut *w, fin)?;
            w.write_all(b"\n")?;
            w.flush()?;
        }
        Ok(())
    };
    let report = Report::new(Shown::default());
    let exposed = report.expose(ctx, cfg.prometheus.as_deref()).await?;
    if let Some(bound) = exposed.prometheus_addr() {
        println!("metrics: Prometheus on http://{bound}/metrics");
    }
    let shown = |scorer: &Scorer| Shown { summary: scorer.summary(), latency: scorer.latency_buckets(&prometheus::LATENCY_BUCKETS_S) };
    let mut sel = Vec::new();
    for t in [Topic::Prediction, Topic::SlipAlert, Topic::SlippingAlert, Topic::Stream(Stream::Events)] {
        sel.extend(keys::topic_selectors(&cfg.robots, t));
    }
    if cfg.image_every_ms > 0 && viz.enabled() {
        sel.extend(keys::topic_selectors(&cfg.robots, Topic::Stream(Stream::Tactile)));
    }
    let (mut rx, subs) = temu_runtime::subscribe_all(&ctx.session, &sel, cfg.queue).await?;
    tracing::info!(selectors = ?sel, "scoring");
    let intake = Intake::new("metrics input dropped");
    let mut scorer = Scorer::new(cfg.decision_threshold);
    let mut shutdown = ctx.shutdown.clone();
    let mut refresh = tokio::time::interval(temu_runtime::report::REFRESH);
    refresh.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let (key, payload) = tokio::select! {
            biased;
            _ = shutdown.wait() => break,
            _ = refresh.tick() => {
                let s = |v: f64| (v * 1e9) as i64;
                scorer.tick(unix_now_ns());
                for fin in scorer.expire(s(cfg.episode_timeout_s), s(cfg.idle_evict_s)) {
                    finalised(&mut viz, &fin)?;
                }
                report.set(&shown(&scorer));
                viz.tick();
                continue;
            }
            m = rx.recv() => match m { Some(m) => m, None => break },
        };
        let rx_ns = unix_now_ns();
        scorer.tick(rx_ns);
        let accepted = match intake.classify(&key, &payload) {
            Some(Inbound::Other { robot, topic: Topic::Prediction }) => match Prediction::from_json(&payload) {
                Ok(p) if p.robot == robot.as_str() => {
                    viz.prediction(&p);
                    for fin in scorer.prediction(&p, rx_ns) {
                        finalised(&mut viz, &fin)?;
                    }
                    true
                }
                Ok(p) => {
                    intake.reject(&format_args!("{key}: prediction names robot {}", p.robot));
                    false
                }
                Err(e) => {
                    intake.reject(&format_args!("{key}: {e}"));
                    false
                }
            },
            Some(Inbound::Other { topic: Topic::SlipAlert, .. }) => match SlipAlert::from_json(&payload) {
                Ok(a) => {
                    viz.alert(&a);
                    scorer.alert(&a, rx_ns);
                    true
                }
                Err(e) => {
                    intake.reject(&format_args!("{key}: {e}"));
                    false
                }
            },
            Some(Inbound::Other { robot, topic: Topic::SlippingAlert }) => match SlippingAlert::from_json(&payload) {
                Ok(a) if a.robot == robot.as_str() => {
                    viz.slipping(&a);
                    scorer.slipping(&a, rx_ns);
                    true
                }
                Ok(a) => {
                    intake.reject(&format_args!("{key}: slipping alert names robot {}", a.robot));
                    false
                }
                Err(e) => {
                    intake.reject(&format_args!("{key}: {e}"));
                    false
                }
            },
            Some(Inbound::Sensor { robot, msg: Message::Event(ev) }) => {
                for fin in scorer.event(robot.as_str(), &ev) {
                    finalised(&mut viz, &fin)?;
                }
                true
            }
            Some(Inbound::Sensor { robot, msg: Message::Tactile(f) }) => {
                viz.tactile(robot.as_str(), &f, cfg.image_every_ms);
                true
            }
            // Topics this service does not subscribe to.
            Some(_) => true,
            None => false,
        };
        if !accepted {
            scorer.malformed();
        }
    }
    subs.stop();
    for fin in scorer.finish() {
        finalised(&mut viz, &fin)?;
    }
    let last = shown(&scorer);
    // `Shown` serialises as the summary alone (the histogram buckets are for Prometheus).
    report.finish(exposed, &last, cfg.summary.as_deref())?;
    let summary = last.summary;
    viz.summary(&summary);
    viz.close();
    Ok(summary)
}

/// The slip-onset table: detection during the slip, false alarms, onset → alert latency.
pub fn format_onset(on: &OnsetScores, alerts: u64) -> String {
    let l = &on.onset_to_alert_ms;
    let sensor = &on.onset_to_sample_ms;
    format!(
        "slip onset (slipping alerts: {alerts}): detected during the slip {} of {} unstable episodes ({} %), {} alerts before the onset; \
         false alarms {} in {} stable episodes ({} per episode, {} % of them alerted)\n\
         | onset → slipping alert, ms | n | p50 | p99 | max |\n|---|---|---|---|---|\n\
         | at the subscriber (sensor time to the completing sample + pipeline wall clock) | {} | {} | {} | {} |\n\
         | of it, sensor time (onset → completing sample) | {} | {} | {} | {} |",
        on.detected,
        on.unstable_episodes,
        pct(on.detection_rate).trim(),
        on.before_onset,
        on.false_alarms,
        on.stable_episodes,
        num(on.false_alarms_per_stable_episode),
        pct(on.stable_episodes_alerted).trim(),
        l.n,
        num(l.p50),
        num(l.p99),
        num(l.max),
        sensor.n,
        num(sensor.p50),
        num(sensor.p99),
        num(sensor.max),
    )
}

fn pct(v: Option<f64>) -> String {
    v.map_or("  -  ".into(), |v| format!("{:5.1}", 100.0 * v))
}

fn num(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

/// The table printed at shutdown (and by the demo).
/// The Wilson score interval (95 %, z = 1.96) of a proportion `p` of `n`
/// trials: what a decision-point accuracy on `n` episodes can claim.
pub fn wilson_interval(p: f64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, z) = (n as f64, 1.96f64);
    let centre = (p + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / (1.0 + z * z / n);
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

pub fn format_summary(s: &Summary) -> String {
    let mut o = String::new();
    use std::fmt::Write;
    let _ = writeln!(
        o,
        "episodes: {} seen, {} labelled ({} unstable), {} without a decision window; {} robots",
        s.episodes_seen, s.episodes_labelled, s.episodes_unstable, s.episodes_without_decision, s.robots
    );
    let _ = writeln!(
        o,
        "predictions: {} ({} degraded, {} without episode); alerts: {}; malformed messages: {}",
        s.predictions, s.degraded_predictions, s.predictions_unscored, s.alerts, s.malformed
    );
    let _ = writeln!(o, "\n| scope | n | acc % | P % | R % | F1 % | TP | FP | TN | FN |\n|---|---|---|---|---|---|---|---|---|---|");
    for (name, sc) in [
        (format!("decision point (p ≥ {})", s.decision_threshold), &s.decision),
        ("sliding windows (pose, stability)".to_string(), &s.sliding),
        ("alerted episodes".to_string(), &s.alert_episodes),
    ] {
        let _ = writeln!(
            o,
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            sc.n,
            pct(sc.accuracy),
            pct(sc.precision),
            pct(sc.recall),
            pct(sc.f1),
            sc.tp,
            sc.fp,
            sc.tn,
            sc.fn_
        );
    }
    if let (Some(acc), n) = (s.decision.accuracy, s.decision.n) {
        let (lo, hi) = wilson_interval(acc, n);
        let _ = writeln!(o, "\ndecision-point accuracy {:.1} % (95 % interval {:.1}–{:.1} %, {n} episodes)", 100.0 * acc, 100.0 * lo, 100.0 * hi);
    }
    if let Some(o2) = s.observable_oracle_accuracy {
        let _ = writeln!(o, "observable oracle accuracy on the same episodes: {:.1} %", 100.0 * o2);
    }
    if let Some(o2) = s.oracle_accuracy {
        let _ = writeln!(o, "full-information oracle accuracy on the same episodes: {:.1} %", 100.0 * o2);
    }
    let l = &s.lead_time_s;
    let _ = writeln!(o, "lead time (slip onset − first alert, s): n {}  mean {}  p50 {}  min {}  max {}", l.n, num(l.mean), num(l.p50), num(l.min), num(l.max));
    if !s.rho.is_empty() {
        let parts: Vec<String> = s.rho.iter().map(|(m, r)| format!("{m} {r:.2} (s {:.2})", s.confidence[m])).collect();
        let _ = writeln!(o, "ρ per modality at the decision point: {}", parts.join(", "));
    }
    if let Some(on) = &s.onset {
        let _ = writeln!(o, "\n{}", format_onset(on, s.slipping_alerts));
    }
    let _ = writeln!(o, "\n| latency, ms | n | p50 | p99 | max |\n|---|---|---|---|---|");
    for stage in core::STAGES {
        if let Some(st) = s.latency_ms.get(stage) {
            let _ = writeln!(o, "| {stage} | {} | {} | {} | {} |", st.n, num(st.p50), num(st.p99), num(st.max));
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::wilson_interval;

    #[test]
    fn wilson_interval_matches_the_closed_form() {
        // 400 of 500 right: 80 % with 95 % interval 76.3–83.3 % (Wilson 1927).
        let (lo, hi) = wilson_interval(0.8, 500);
        assert!((lo - 0.7627).abs() < 5e-4 && (hi - 0.8327).abs() < 5e-4, "{lo} {hi}");
        // 60 episodes give about ±10 points; none gives no information.
        let (lo, hi) = wilson_interval(0.783, 60);
        assert!(hi - lo > 0.19 && hi - lo < 0.23, "{lo} {hi}");
        assert_eq!(wilson_interval(0.5, 0), (0.0, 1.0));
        assert_eq!(wilson_interval(1.0, 10).1, 1.0);
    }

    /// The Rerun file's defaults bound the service's memory (rotation) and
    /// its chunk count (batching); values that cannot work are refused by name.
    #[test]
    fn rerun_file_settings_default_to_bounded_memory_and_bad_ones_are_refused() {
        let ok = super::MetricsConfig::default();
        ok.validate().unwrap();
        assert!(ok.rrd_rotate_mb > 0 && ok.rrd_flush_s >= 1.0, "{} MiB, {} s", ok.rrd_rotate_mb, ok.rrd_flush_s);
        for (cfg, field) in [
            (super::MetricsConfig { rrd_flush_s: 0.0, ..ok.clone() }, "rrd_flush_s"),
            (super::MetricsConfig { rrd_flush_s: f64::NAN, ..ok.clone() }, "rrd_flush_s"),
            (super::MetricsConfig { rrd_flush_s: 600.0, ..ok.clone() }, "rrd_flush_s"),
            (super::MetricsConfig { rrd_rotate_s: -1.0, ..ok.clone() }, "rrd_rotate_s"),
        ] {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
    }
}
