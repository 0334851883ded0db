//! Rerun logging, with a blueprint that lays the recording out.
//!
//! Entity paths, per robot `robots/<r>/`:
//!
//! | entity | what |
//! |---|---|
//! | `p_slip` | the predictive model's p_slip (line) |
//! | `threshold/decision` | the scores' decision threshold, logged with each prediction (line) |
//! | `threshold/alert` | the alert threshold, from the robot's last alert on (line) |
//! | `alert` | a marker at p_slip for each slip alert |
//! | `slipping` | a marker at p_slipping for each slipping alert (slip-onset model) |
//! | `probe/<modality>` | the per-modality probe probabilities (lines) |
//! | `degraded` | how many modalities were imputed (line) |
//! | `alerts` | text log (warning level) of slip and slipping alerts |
//! | `events` | text log of degraded-mode changes and finalised episodes |
//! | `tactile` | tactile frames, rate-limited |
//!
//! and `summary` (the final table, markdown). Timelines: `sensor_time`
//! (the robot's clock, seconds) and Rerun's log time.
//!
//! The blueprint ([`blueprint`]) has a fleet overview on top (every robot's
//! p_slip, the fleet's alert log, the summary) and one row per robot (p_slip
//! with its thresholds and alert markers, the probes and degraded count, the
//! tactile image, the robot's log); it is sent again whenever a robot appears.
//!
//! Sinks: an `.rrd` file (rotated by size or age: `name.rrd`, then
//! `name.1.rrd`, `name.2.rrd`, … each complete with its blueprint and
//! series styles), a live viewer (`--rerun-connect`), or a web viewer this
//! service hosts (`--rerun-serve`: the viewer over HTTP, the data over gRPC).
//!
//! A Rerun error (disk full, viewer gone) is logged once and turns logging
//! off; it never stops scoring.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use rerun::blueprint::{Blueprint, BlueprintActivation, ContainerLike, Horizontal, Spatial2DView, TextDocumentView, TextLogView, TimeSeriesView, Vertical};
use rerun::components::MarkerShape;
use temu_schemas::inference::{Prediction, SlipAlert, SlippingAlert};
use temu_schemas::messages::{ImageEncoding, ImageFrame};

use crate::core::{FinalisedEpisode, Summary};
use crate::MetricsConfig;

/// Where the recording goes.
enum Sink {
    /// Files, rotated: the configured path, then `stem.1.rrd`, `stem.2.rrd`, …
    File { base: PathBuf, index: u32, opened: Instant },
    Connect,
    /// The hosted web viewer's server (kept alive with the recording; its
    /// type is not exported by the SDK).
    Serve { _web: Box<dyn std::any::Any + Send> },
    Off,
}

pub struct Viz {
    rec: Option<rerun::RecordingStream>,
    sink: Sink,
    rotate_bytes: u64,
    /// How long the file sink batches data per chunk.
    flush: Duration,
    rotate_after: Option<Duration>,
    decision_threshold: f64,
    robots: BTreeSet<String>,
    /// The robots in the order they appeared (their colours).
    order: Vec<String>,
    alert_threshold: BTreeMap<String, f64>,
    last_p: BTreeMap<String, f64>,
    last_image: BTreeMap<String, i64>,
    last_degraded: BTreeMap<String, Vec<String>>,
    /// Every `.rrd` file written so far.
    pub files: Vec<PathBuf>,
    /// Rotated-out files still being flushed and closed, each on its own
    /// thread so that the receive loop never waits for one (a stalled
    /// subscriber holds its publishers' shared-memory buffers).
    closing: Vec<std::thread::JoinHandle<()>>,
}

/// p_slip colours, one per robot in the order they appear (then again).
const PALETTE: [[u8; 3]; 8] =
    [[40, 110, 220], [0, 160, 120], [230, 120, 0], [160, 80, 200], [200, 50, 90], [110, 160, 30], [20, 170, 200], [150, 110, 60]];

/// The `index`-th file of a rotated recording: the base path, then `stem.<index>.rrd`.
pub fn rotated_path(base: &Path, index: u32) -> PathBuf {
    if index == 0 {
        return base.to_path_buf();
    }
    let stem = base.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "temu-metrics".into());
    base.with_file_name(format!("{stem}.{index}.rrd"))
}

/// The layout: a fleet overview, then one row per robot.
pub fn blueprint(robots: &BTreeSet<String>) -> Blueprint {
    let mut fleet_p = TimeSeriesView::new("fleet: p_slip").with_origin("/robots");
    fleet_p = fleet_p.with_contents(robots.iter().map(|r| format!("+ /robots/{r}/p_slip")).collect::<Vec<_>>());
    let fleet_alerts = TextLogView::new("fleet: alerts").with_origin("/robots").with_contents(robots.iter().map(|r| format!("+ /robots/{r}/alerts")).collect::<Vec<_>>());
    let summary = TextDocumentView::new("summary").with_origin("/summary");
    let mut rows: Vec<ContainerLike> =
        vec![Horizontal::new([fleet_p.into(), fleet_alerts.into(), summary.into()]).with_name("fleet").with_column_shares([2.0, 2.0, 1.0]).into()];
    for r in robots {
        let base = format!("/robots/{r}");
        let p = TimeSeriesView::new(format!("{r}: p_slip, thresholds, alerts")).with_origin(base.clone()).with_contents([
            format!("+ {base}/p_slip"),
            format!("+ {base}/threshold/**"),
            format!("+ {base}/alert"),
            format!("+ {base}/slipping"),
        ]);
        let probes =
            TimeSeriesView::new(format!("{r}: probes, imputed modalities")).with_origin(base.clone()).with_contents([format!("+ {base}/probe/**"), format!("+ {base}/degraded")]);
        let tactile = Spatial2DView::new(format!("{r}: tactile")).with_origin(format!("{base}/tactile"));
        let log = TextLogView::new(format!("{r}: log")).with_origin(base.clone()).with_contents([format!("+ {base}/alerts"), format!("+ {base}/events")]);
        rows.push(
            Horizontal::new([p.into(), probes.into(), tactile.into(), log.into()])
                .with_name(format!("robot {r}"))
                .with_column_shares([3.0, 2.0, 1.5, 2.0])
                .into(),
        );
    }
    Blueprint::new(Vertical::new(rows)).with_auto_views(false).with_auto_layout(false)
}

/// A Rerun file whose data is batched for `flush` per chunk (8 MiB at most),
/// on the `sensor_time` timeline alone.
fn open_file(path: &Path, flush: Duration) -> Result<rerun::RecordingStream> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| anyhow!("creating {}: {e}", dir.display()))?;
    }
    let batching = rerun::log::ChunkBatcherConfig { flush_tick: flush, flush_num_bytes: 8 << 20, ..rerun::log::ChunkBatcherConfig::DEFAULT };
    let rec = rerun::RecordingStreamBuilder::new("temu")
        .batcher_config(batching)
        .save(path)
        .map_err(|e| anyhow!("opening the Rerun file {}: {e}", path.display()))?;
    // Everything is on `sensor_time`; the wall clock of logging would double the index columns of every chunk.
    rec.set_log_time_enabled(false);
    Ok(rec)
}

/// `host:port` → (host, port).
fn split_addr(addr: &str) -> Result<(String, u16)> {
    let (host, port) = addr.rsplit_once(':').ok_or_else(|| anyhow!("`{addr}` is not host:port"))?;
    Ok((host.to_string(), port.parse().map_err(|_| anyhow!("`{addr}`: bad port"))?))
}

impl Viz {
    pub fn open(cfg: &MetricsConfig) -> Result<Viz> {
        let (rec, sink) = if let Some(url) = &cfg.rerun_connect {
            let rec = rerun::RecordingStreamBuilder::new("temu")
                .connect_grpc_opts(url.clone())
                .map_err(|e| anyhow!("connecting to the Rerun viewer at {url}: {e}"))?;
            (Some(rec), Sink::Connect)
        } else if let Some(web) = &cfg.rerun_serve {
            let (host, web_port) = split_addr(web)?;
            let grpc_port = cfg.rerun_grpc_port;
            let rec = rerun::RecordingStreamBuilder::new("temu")
                .serve_grpc_opts(&host, grpc_port, rerun::ServerOptions { memory_limit: rerun::MemoryLimit::parse(&format!("{}MB", cfg.rerun_serve_memory_mb)).map_err(|e| anyhow!("{e}"))?, ..Default::default() })
                .map_err(|e| anyhow!("serving Rerun data over gRPC on {host}:{grpc_port}: {e}"))?;
            let data = format!("rerun+http://{host}:{grpc_port}/proxy");
            let server = rerun::serve_web_viewer(rerun::web_viewer::WebViewerConfig {
                bind_ip: host.clone(),
                web_port: web_port.into(),
                connect_to: vec![data.clone()],
                open_browser: false,
                ..Default::default()
            })
            .map_err(|e| anyhow!("hosting the Rerun web viewer on {web}: {e}"))?;
            let url = format!("{}?url={}", server.server_url(), percent_encoding::utf8_percent_encode(&data, percent_encoding::NON_ALPHANUMERIC));
            tracing::info!(%url, "Rerun web viewer");
            println!("metrics: Rerun web viewer on {url}");
            (Some(rec), Sink::Serve { _web: Box::new(server) })
        } else if let Some(path) = &cfg.rrd {
            (Some(open_file(path, Duration::from_secs_f64(cfg.rrd_flush_s))?), Sink::File { base: path.clone(), index: 0, opened: Instant::now() })
        } else {
            (None, Sink::Off)
        };
        let files = match &sink {
            Sink::File { base, .. } => vec![base.clone()],
            _ => Vec::new(),
        };
        Ok(Viz {
            rec,
            sink,
            rotate_bytes: cfg.rrd_rotate_mb.saturating_mul(1 << 20),
            flush: Duration::from_secs_f64(cfg.rrd_flush_s),
            rotate_after: (cfg.rrd_rotate_s > 0.0).then(|| Duration::from_secs_f64(cfg.rrd_rotate_s)),
            decision_threshold: f64::from(cfg.decision_threshold),
            robots: BTreeSet::new(),
            order: Vec::new(),
            alert_threshold: BTreeMap::new(),
            last_p: BTreeMap::new(),
            last_image: BTreeMap::new(),
            last_degraded: BTreeMap::new(),
            files,
            closing: Vec::new(),
        })
    }

    pub fn enabled(&self) -> bool {
        self.rec.is_some()
    }

    fn with(&mut self, f: impl FnOnce(&rerun::RecordingStream) -> rerun::RecordingStreamResult<()>) {
        if let Some(rec) = &self.rec {
            if let Err(e) = f(rec) {
                tracing::error!("Rerun logging failed, turning it off: {e}");
                self.rec = None;
            }
        }
    }

    /// The series styles of a robot (static: they hold for the whole recording);
    /// `index` picks its p_slip colour, so the fleet view tells robots apart.
    fn styles(rec: &rerun::RecordingStream, r: &str, index: usize) -> rerun::RecordingStreamResult<()> {
        let base = format!("robots/{r}");
        let line = |name: &str, rgb: [u8; 3], width: f32| rerun::SeriesLines::new().with_names([name]).with_colors([rgb]).with_widths([width]);
        rec.log_static(format!("{base}/p_slip"), &line(&format!("{r} p_slip"), PALETTE[index % PALETTE.len()], 2.0))?;
        rec.log_static(format!("{base}/threshold/decision"), &line("decision threshold", [150, 150, 150], 1.0))?;
        rec.log_static(format!("{base}/threshold/alert"), &line("alert threshold", [220, 60, 50], 1.0))?;
        rec.log_static(format!("{base}/degraded"), &line("imputed modalities", [120, 120, 120], 1.5))?;
        let marker = |name: &str, rgb: [u8; 3], shape: MarkerShape| {
            rerun::SeriesPoints::new().with_names([name]).with_colors([rgb]).with_markers([shape]).with_marker_sizes([6.0])
        };
        rec.log_static(format!("{base}/alert"), &marker("slip alert", [220, 30, 30], MarkerShape::Cross))?;
        rec.log_static(format!("{base}/slipping"), &marker("slipping alert", [240, 140, 0], MarkerShape::Diamond))
    }

    /// A robot's first message: its styles, and the blueprint with its row.
    fn robot(&mut self, r: &str) {
        if self.robots.contains(r) {
            return;
        }
        self.robots.insert(r.to_owned());
        self.order.push(r.to_owned());
        let (bp, index) = (blueprint(&self.robots), self.order.len() - 1);
        self.with(|rec| {
            Self::styles(rec, r, index)?;
            bp.send(rec, BlueprintActivation { make_active: true, make_default: true })
        });
    }

    pub fn prediction(&mut self, p: &Prediction) {
        self.robot(&p.robot);
        let base = format!("robots/{}", p.robot);
        let changed = self.last_degraded.get(&p.robot) != Some(&p.degraded);
        if changed {
            self.last_degraded.insert(p.robot.clone(), p.degraded.clone());
        }
        self.last_p.insert(p.robot.clone(), f64::from(p.p_slip));
        let (decision, alert) = (self.decision_threshold, self.alert_threshold.get(&p.robot).copied());
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", p.window_end_ns as f64 / 1e9);
            rec.log(format!("{base}/p_slip"), &rerun::Scalars::single(f64::from(p.p_slip)))?;
            rec.log(format!("{base}/threshold/decision"), &rerun::Scalars::single(decision))?;
            if let Some(t) = alert {
                rec.log(format!("{base}/threshold/alert"), &rerun::Scalars::single(t))?;
            }
            for (m, v) in &p.probes {
                rec.log(format!("{base}/probe/{m}"), &rerun::Scalars::single(f64::from(*v)))?;
            }
            rec.log(format!("{base}/degraded"), &rerun::Scalars::single(p.degraded.len() as f64))?;
            if changed {
                let text = if p.degraded.is_empty() { "all modalities present".to_string() } else { format!("degraded: {} imputed", p.degraded.join(", ")) };
                rec.log(format!("{base}/events"), &rerun::TextLog::new(text))?;
            }
            Ok(())
        });
    }

    pub fn alert(&mut self, a: &SlipAlert) {
        self.robot(&a.robot);
        self.alert_threshold.insert(a.robot.clone(), f64::from(a.threshold));
        let base = format!("robots/{}", a.robot);
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", a.window_end_ns as f64 / 1e9);
            rec.log(format!("{base}/alert"), &rerun::Scalars::single(f64::from(a.p_slip)))?;
            rec.log(format!("{base}/threshold/alert"), &rerun::Scalars::single(f64::from(a.threshold)))?;
            rec.log(format!("{base}/alerts"), &rerun::TextLog::new(alert_text(a)).with_level(rerun::TextLogLevel::WARN))
        });
    }

    /// A slipping alert of the slip-onset model: a marker on its own series and a line in the alert log.
    pub fn slipping(&mut self, a: &SlippingAlert) {
        self.robot(&a.robot);
        let base = format!("robots/{}", a.robot);
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", a.frame_stamp_ns as f64 / 1e9);
            rec.log(format!("{base}/slipping"), &rerun::Scalars::single(f64::from(a.p_slipping)))?;
            rec.log(format!("{base}/alerts"), &rerun::TextLog::new(slipping_text(a)).with_level(rerun::TextLogLevel::WARN))
        });
    }

    pub fn episode(&mut self, e: &FinalisedEpisode) {
        self.robot(&e.robot);
        let base = format!("robots/{}", e.robot);
        let text = format!(
            "episode {} ({}): label {}, decision p {}, alerted {}, lead {}",
            e.episode,
            e.object,
            e.unstable.map_or("none", |u| if u { "unstable" } else { "stable" }),
            e.decision_p.map_or("-".into(), |p| format!("{p:.3}")),
            if e.alerted { "yes" } else { "no" },
            e.lead_time_s.map_or("-".into(), |l| format!("{l:.2} s"))
        );
        self.with(|rec| rec.log(format!("{base}/events"), &rerun::TextLog::new(text)));
    }

    pub fn tactile(&mut self, robot: &str, f: &ImageFrame, every_ms: u64) {
        if self.rec.is_none() || f.encoding != ImageEncoding::Rgb8 || f.expected_len() != Some(f.data.len()) {
            return;
        }
        let t = f.header.stamp_ns;
        if self.last_image.get(robot).is_some_and(|&l| t >= l && t - l < every_ms as i64 * 1_000_000) {
            return;
        }
        self.robot(robot);
        self.last_image.insert(robot.to_owned(), t);
        let (w, h) = (f.width, f.height);
        let data = f.data.clone();
        self.with(|rec| {
            rec.set_duration_secs("sensor_time", t as f64 / 1e9);
            rec.log(format!("robots/{robot}/tactile"), &rerun::Image::from_rgb24(data, [w, h]))
        });
    }

    /// Rotates the file when it has grown past `rrd_rotate_mb` or is older
    /// than `rrd_rotate_s`: the next file starts with the blueprint and the
    /// styles of every robot seen.
    pub fn tick(&mut self) {
        let Sink::File { base, index, opened } = &mut self.sink else { return };
        if self.rec.is_none() {
            return;
        }
        let path = rotated_path(base, *index);
        let big = self.rotate_bytes > 0 && std::fs::metadata(&path).is_ok_and(|m| m.len() >= self.rotate_bytes);
        let old = self.rotate_after.is_some_and(|d| opened.elapsed() >= d);
        if !(big || old) {
            return;
        }
        let next = rotated_path(base, *index + 1);
        self.closing.retain(|t| !t.is_finished());
        if let Some(rec) = self.rec.take() {
            let closed = path.clone();
            let close = move || {
                if let Err(e) = rec.flush_blocking() {
                    tracing::error!("flushing the Rerun recording {}: {e}", closed.display());
                }
                drop(rec);
                // The file's batches and footer index are freed now; give their pages back.
                temu_runtime::malloc::release_free_memory();
            };
            match std::thread::Builder::new().name("rerun-close".into()).spawn(close) {
                Ok(t) => self.closing.push(t),
                Err(e) => tracing::error!("closing the Rerun recording {} on a thread: {e}", path.display()),
            }
        }
        match open_file(&next, self.flush) {
            Ok(rec) => {
                *index += 1;
                *opened = Instant::now();
                tracing::info!(from = %path.display(), to = %next.display(), "Rerun recording rotated");
                self.files.push(next);
                self.rec = Some(rec);
                let (order, bp) = (self.order.clone(), blueprint(&self.robots));
                self.with(|rec| {
                    for (i, r) in order.iter().enumerate() {
                        Self::styles(rec, r, i)?;
                    }
                    bp.send(rec, BlueprintActivation { make_active: true, make_default: true })
                });
            }
            Err(e) => tracing::error!("Rerun rotation failed, turning Rerun logging off: {e:#}"),
        }
    }

    pub fn summary(&mut self, s: &Summary) {
        let text = crate::format_summary(s);
        self.with(|rec| rec.log_static("summary", &rerun::TextDocument::from_markdown(text)));
    }

    /// Flushes the current file and waits for the rotated ones still closing.
    pub fn close(&mut self) {
        if let Some(rec) = self.rec.take() {
            if let Err(e) = rec.flush_blocking() {
                tracing::error!("flushing the Rerun recording: {e}");
            }
        }
        for t in self.closing.drain(..) {
            if t.join().is_err() {
                tracing::error!("closing a rotated Rerun recording panicked");
            }
        }
    }
}

impl Drop for Viz {
    /// A service that ends early (an error) still leaves every file complete.
    fn drop(&mut self) {
        self.close();
    }
}

/// `SLIP ALERT episode 2: p_slip 0.912 ≥ 0.85 for 4 windows` (episode `-` when unknown).
pub fn alert_text(a: &SlipAlert) -> String {
    format!(
        "SLIP ALERT episode {}: p_slip {:.3} ≥ {:.2} for {} windows{}",
        a.episode.map_or("-".to_string(), |e| e.to_string()),
        a.p_slip,
        a.threshold,
        a.consecutive,
        if a.degraded.is_empty() { String::new() } else { format!(" (degraded: {})", a.degraded.join(", ")) }
    )
}

/// `SLIPPING episode 3: p_slipping 0.910 ≥ 0.50 at frame t=14.033 s`.
pub fn slipping_text(a: &SlippingAlert) -> String {
    format!(
        "SLIPPING episode {}: p_slipping {:.3} ≥ {:.2} at frame t={:.3} s{}",
        a.episode.map_or("-".to_string(), |e| e.to_string()),
        a.p_slipping,
        a.threshold,
        a.frame_stamp_ns as f64 / 1e9,
        if a.degraded.is_empty() { String::new() } else { format!(" (degraded: {})", a.degraded.join(", ")) }
    )
}
