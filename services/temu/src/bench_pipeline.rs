//! The serving-pipeline part of `temu bench`: floors (raw Zenoh half round
//! trips at the pipeline's payload sizes, bare ONNX Runtime on one window),
//! the pipeline's latency per stage and end to end, and its capacity in
//! simulated robots — all measured in one run on this machine, so the
//! ratios compare like with like.
//!
//! Topology, as deployed: one `temu router`; every service and the
//! measuring session are its clients over loopback TCP. The floors use the
//! same topology (client → router → client).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;
use temu_runtime::report::read_summary;
use crate::demo::{RouterAddr, Transport};
use temu_runtime::{free_port, zerr, TlsFiles, ZenohConfig};
use temu_schemas::inference::{unix_now_ns, Prediction, SlipAlert};
use temu_schemas::keys::{self, Topic};

use crate::demo::Proc;
use temu_runtime::histogram::Histogram;

/// p50 / p99 / max of a sample.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Dist {
    pub n: usize,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Dist {
    /// From the shared fixed-memory histogram (`temu_runtime::histogram`,
    /// as the metrics service's latencies); NaN when empty.
    pub fn of(v: Vec<f64>) -> Dist {
        Dist::from_histogram(&Histogram::of(v, Histogram::new(1e-3, 1e9)))
    }

    pub fn from_histogram(h: &Histogram) -> Dist {
        let s = h.summary();
        Dist { n: s.n as usize, p50: s.p50.unwrap_or(f64::NAN), p99: s.p99.unwrap_or(f64::NAN), max: s.max.unwrap_or(f64::NAN) }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Floor {
    pub what: String,
    pub bytes: usize,
    /// Half round trip, µs.
    pub half_rtt_us: Dist,
}

#[derive(Debug, Clone, Serialize)]
pub struct ServiceLoad {
    pub service: String,
    /// Mean CPU over the step, % of one core.
    pub cpu_pct: f64,
    /// Peak resident set, MB.
    pub rss_mb: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Step {
    pub robots: u64,
    pub seconds: f64,
    pub windows: u64,
    pub predictions: u64,
    /// Windows put by the windower that never came back as a prediction.
    pub windows_lost: u64,
    /// Windows the inference queue dropped (oldest first).
    pub queue_dropped: u64,
    /// Sensor samples the windower dropped: refused (late, duplicate, …) or
    /// lost to a full input lane.
    pub window_input_dropped: u64,
    /// Last sample at the windower → prediction here, ms.
    pub e2e_ms: Dist,
    pub mean_batch: f64,
    pub load: Vec<ServiceLoad>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PipelineBench {
    /// How every process, and the floors' clients, reached the router (the secure step: mTLS over QUIC).
    pub transport: Transport,
    pub floors: Vec<Floor>,
    /// Bare ONNX Runtime, default model, one window, batch 1, one thread, µs.
    pub ort_us: Dist,
    /// The same, one run every `ort_cadence_ms` with the thread idle in
    /// between (the latency run's cadence: 4 robots' windows), µs.
    pub ort_cadence_us: Dist,
    pub ort_cadence_ms: f64,
    pub window_bytes: usize,
    /// Per-stage latency of the latency run, ms: window (assembly + encode +
    /// put), transport, queue (batching), inference, publish, prediction e2e, alert e2e.
    pub stages_ms: Vec<(String, Dist)>,
    /// Window decode and prediction JSON encode, µs (in-process).
    pub decode_window_us: Dist,
    pub encode_prediction_us: Dist,
    pub alerts: usize,
    pub steps: Vec<Step>,
    /// The latency run (first capacity step) under the secure profile: mTLS over QUIC and the fleet's ACL.
    pub secure_step: Option<Step>,
    /// The slip-onset model's run (its own windowing and inference services), when the model is shipped.
    pub onset: Option<OnsetBench>,
    /// Both models at once, each with its own windowing and inference service (what `temu demo` runs).
    pub both: Option<BothBench>,
}

/// Both models served at once on one router — the predictive model and the slip-onset model, each with its own
/// windowing and inference service, as `temu demo` runs them — simulated robots in real time: issue 16's
/// "32 robots with both models and a one-frame hop" capacity figure.
#[derive(Debug, Clone, Serialize)]
pub struct BothBench {
    pub robots: u64,
    pub seconds: f64,
    /// How every process reached the router.
    pub transport: Transport,
    /// Per model (`predictive`, `onset`): windows, predictions, lost, queue drops, windower input drops, end to
    /// end; each step's own `load` is empty (the processes are in `load`).
    pub models: Vec<(String, Step)>,
    /// Mean CPU and peak RSS of every process: ingest, window, window-onset, infer, infer-onset, router.
    pub load: Vec<ServiceLoad>,
}

/// The slip-onset model through its own pipeline (`temu window --task onset`, `temu infer` with the onset
/// model), simulated robots in real time: onset → `slipping` alert at a subscriber, scored by the metrics
/// service's own scorer on the episodes' ground truth, and the pipeline part against its floors.
#[derive(Debug, Clone, Serialize)]
pub struct OnsetBench {
    pub step: Step,
    /// Bare ONNX Runtime, onset model, one window, batch 1, one thread, µs.
    pub ort_us: Dist,
    pub window_bytes: usize,
    /// Raw Zenoh half round trip at the onset window's size and at the prediction's, µs (same run).
    pub window_floor_us: Dist,
    pub prediction_floor_us: Dist,
    /// Last sample at the windower → slipping alert here, ms.
    pub alert_e2e_ms: Dist,
    pub scores: temu_metrics::core::OnsetScores,
    pub slipping_alerts: u64,
}

/// How the floors measured at the latency run's cadence are named (the suffix of their `what`).
const CADENCE_NOTE: &str = "paced as the latency run's windows come, idle in between";

/// A floor's payload: its name, its size, and whether it is allocated in a
/// shared-memory pool each round, as the windowing service sends windows
/// (the others are heap payloads, as the other services send theirs; Zenoh
/// itself may carry those over shared memory between local processes).
type FloorSize<'a> = (&'a str, usize, bool);

/// Raw Zenoh half round trips through the router at each payload size,
/// between two clients opened with `ping` and `pong`: back to back, or with
/// both sides idle for `gap` before each round (as a service's messages come
/// at a fleet's cadence).
async fn zenoh_floors(ping: &ZenohConfig, pong: &ZenohConfig, sizes: &[FloorSize<'_>], rounds: usize, gap: Option<Duration>) -> Result<Vec<Floor>> {
    let ping = ping.open().await?;
    let pong = pong.open().await?;
    let echo_pub = pong.declare_publisher("temu/bench/pong").express(true).await.map_err(zerr)?;
    let echo = pong.declare_subscriber("temu/bench/ping").await.map_err(zerr)?;
    let echo_task = tokio::spawn(async move {
        while let Ok(s) = echo.recv_async().await {
            let _ = echo_pub.put(s.payload().clone()).await;
        }
    });
    let back = ping.declare_subscriber("temu/bench/pong").await.map_err(zerr)?;
    let out_pub = ping.declare_publisher("temu/bench/ping").express(true).await.map_err(zerr)?;
    // Wait for the route.
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        out_pub.put(vec![0u8; 8]).await.map_err(zerr)?;
        if tokio::time::timeout(Duration::from_millis(100), back.recv_async()).await.is_ok() {
            break;
        }
        if Instant::now() > deadline {
            bail!("the ping-pong route never came up");
        }
    }
    while tokio::time::timeout(Duration::from_millis(50), back.recv_async()).await.is_ok() {}
    let mut floors = Vec::new();
    let pool = match sizes.iter().filter(|s| s.2).map(|s| s.1).max() {
        Some(max) => Some(temu_runtime::shm::ShmPool::new(max.saturating_mul(16))?),
        None => None,
    };
    for &(what, bytes, shm) in sizes {
        let payload = vec![0x5au8; bytes];
        let mut half = Vec::with_capacity(rounds);
        for i in 0..rounds + 5 {
            if let Some(gap) = gap {
                tokio::time::sleep(gap).await;
            }
            let t = Instant::now();
            let z = match (&pool, shm) {
                // Allocated and written each round, as the windowing service does.
                (Some(pool), true) => pool.payload(bytes, |b| b.copy_from_slice(&payload)).0,
                _ => zenoh::bytes::ZBytes::from(payload.clone()),
            };
            out_pub.put(z).await.map_err(zerr)?;
            tokio::time::timeout(Duration::from_secs(5), back.recv_async()).await.context("pong lost")?.map_err(|e| anyhow!("{e}"))?;
            if i >= 5 {
                half.push(t.elapsed().as_secs_f64() * 1e6 / 2.0);
            }
        }
        let what = if shm { format!("{what}, shared memory") } else { what.to_string() };
        floors.push(Floor { what, bytes, half_rtt_us: Dist::of(half) });
    }
    echo_task.abort();
    ping.close().await.map_err(zerr)?;
    pong.close().await.map_err(zerr)?;
    Ok(floors)
}

/// CPU seconds (user + system) and resident memory (MB) of a process, read
/// with `procfs` (the kernel's tick rate and page size, not assumed ones).
pub(crate) fn proc_stat(pid: u32) -> Option<(f64, f64)> {
    let stat = procfs::process::Process::new(i32::try_from(pid).ok()?).ok()?.stat().ok()?;
    let cpu_s = (stat.utime + stat.stime) as f64 / procfs::ticks_per_second() as f64;
    let rss_mb = (stat.rss * procfs::page_size()) as f64 / (1024.0 * 1024.0);
    Some((cpu_s, rss_mb))
}

struct Pipeline {
    addr: RouterAddr,
    logs: PathBuf,
    router: Proc,
    window: Proc,
    infer: Proc,
}

/// The secure profile of a bench run: a fleet made for it (`temu certs`), every link mTLS over QUIC, the
/// router enforcing the fleet's access control.
#[derive(Clone)]
struct Secure {
    fleet: PathBuf,
}

impl Secure {
    fn make(dir: &Path, robots: u64) -> Result<Secure> {
        let fleet = dir.join("fleet");
        temu_runtime::certs::make_fleet(&temu_runtime::certs::CertsRequest {
            dir: fleet.clone(),
            ingest: vec![("bench".into(), (0..robots).map(crate::sim_cmd::robot_id).collect())],
            days: 2,
            ..Default::default()
        })?;
        Ok(Secure { fleet })
    }

    fn identity(&self, cn: &str) -> TlsFiles {
        TlsFiles { ca: self.fleet.join("ca.pem"), cert: self.fleet.join(cn).join("cert.pem"), key: self.fleet.join(cn).join("key.pem") }
    }

    fn flags(&self, cn: &str) -> Vec<String> {
        let t = self.identity(cn);
        [("--tls-ca", t.ca), ("--tls-cert", t.cert), ("--tls-key", t.key)].into_iter().flat_map(|(f, p)| [f.to_string(), p.display().to_string()]).collect()
    }
}

/// A client session config of the run, as `cn` in the secure profile.
fn run_client(addr: &RouterAddr, secure: Option<&Secure>, cn: &str) -> ZenohConfig {
    ZenohConfig { tls: secure.map(|s| s.identity(cn)), ..addr.client() }
}

async fn start_pipeline(dir: &Path, spec: &Path, model: &Path, transport: Transport, secure: Option<&Secure>) -> Result<Pipeline> {
    start_pipeline_for(dir, spec, model, transport, secure, temu_schemas::keys::Task::Predictive).await
}

async fn start_pipeline_for(
    dir: &Path,
    spec: &Path,
    model: &Path,
    transport: Transport,
    secure: Option<&Secure>,
    task: temu_schemas::keys::Task,
) -> Result<Pipeline> {
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let addr = RouterAddr::for_run(transport, secure.is_some(), dir)?;
    let ep = addr.endpoint();
    let c = |cn: &str, v: &[&str]| {
        let mut v: Vec<String> = v.iter().map(|s| s.to_string()).collect();
        v.extend(["--mode", "client", "--connect", &ep, "--no-multicast"].iter().map(|s| s.to_string()));
        if let Some(s) = secure {
            v.extend(s.flags(cn));
        }
        v
    };
    let mut r = vec!["router".to_string(), "--listen".into(), ep.clone(), "--no-multicast".into()];
    if let Some(s) = secure {
        r.extend(["--zenoh-config".to_string(), s.fleet.join("router.json5").display().to_string()]);
    }
    let router = crate::demo::spawn("router", &logs, &r)?;
    if secure.is_none() {
        addr.wait_listening(Duration::from_secs(10))?;
    }
    let summary = |name: &str| logs.join(format!("{name}.summary.json")).display().to_string();
    let window = crate::demo::spawn(
        "window",
        &logs,
        &c("temu-window", &["window", "--spec", &spec.display().to_string(), "--task", task.name(), "--summary", &summary("window")]),
    )?;
    let infer = crate::demo::spawn("infer", &logs, &c("temu-infer", &["infer", "--model", &model.display().to_string(), "--summary", &summary("infer")]))?;
    Ok(Pipeline { addr, logs, router, window, infer })
}

/// One capacity step: `robots` simulated robots in real time for `seconds`.
async fn step(
    dir: &Path,
    spec: &Path,
    model: &Path,
    robots: u64,
    seconds: f64,
    transport: Transport,
    secure: Option<&Secure>,
) -> Result<(Step, Vec<Prediction>, Vec<(SlipAlert, i64)>, Vec<i64>)> {
    let mut p = start_pipeline(dir, spec, model, transport, secure).await?;
    let session = open_retrying(&run_client(&p.addr, secure, "temu-operator"), Duration::from_secs(20)).await?;
    let preds = session.declare_subscriber(keys::topic_selector(None, Topic::Prediction)).await.map_err(zerr)?;
    let alerts = session.declare_subscriber(keys::topic_selector(None, Topic::SlipAlert)).await.map_err(zerr)?;
    crate::demo::wait_services(&session, &["window", "infer"], &mut [], &p.logs, Duration::from_secs(60)).await?;
    let ep = p.addr.endpoint();
    let mut ingest_args: Vec<String> = ["ingest", "--robots", &robots.to_string(), "--seed", "1", "--mode", "client", "--connect", &ep, "--no-multicast"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if let Some(s) = secure {
        ingest_args.extend(s.flags("temu-ingest-bench"));
    }
    let mut ingest = crate::demo::spawn("ingest", &p.logs, &ingest_args)?;
    let pids = [("ingest", ingest.pid()), ("window", p.window.pid()), ("infer", p.infer.pid()), ("router", p.router.pid())];
    let start_stats: Vec<Option<(f64, f64)>> = pids.iter().map(|(_, pid)| proc_stat(*pid)).collect();
    let mut peak_rss = vec![0f64; pids.len()];
    let t0 = Instant::now();
    let mut got_preds = Vec::new();
    let mut rx_ns = Vec::new();
    let mut got_alerts = Vec::new();
    let mut next_sample = Instant::now();
    let end = t0 + Duration::from_secs_f64(seconds);
    let mut cpu_end: Vec<Option<(f64, f64)>> = vec![None; pids.len()];
    loop {
        let now = Instant::now();
        if now >= next_sample {
            sample_peak_rss(&pids, &mut peak_rss);
            next_sample = now + Duration::from_millis(500);
        }
        if now >= end {
            cpu_end = pids.iter().map(|(_, pid)| proc_stat(*pid)).collect();
            break;
        }
        tokio::select! {
            s = preds.recv_async() => {
                let s = s.map_err(|e| anyhow!("{e}"))?;
                rx_ns.push(unix_now_ns());
                got_preds.push(Prediction::from_json(&s.payload().to_bytes())?);
            }
            s = alerts.recv_async() => {
                let s = s.map_err(|e| anyhow!("{e}"))?;
                got_alerts.push((SlipAlert::from_json(&s.payload().to_bytes())?, unix_now_ns()));
            }
            _ = tokio::time::sleep(Duration::from_millis(50)) => {}
        }
    }
    let elapsed = t0.elapsed().as_secs_f64();
    ingest.interrupt();
    ingest.wait(Duration::from_secs(30))?;
    // Stop the windowing service (it puts what it holds) and wait for the prediction of every window it put, or
    // `QUIET` without one: what is missing then is lost, not late (a window put as the service stopped, after a
    // fixed drain, was counted lost here).
    let put = stop_windowing(&mut p.window, &p.logs.join("window.summary.json"))?;
    let mut last_rx = Instant::now();
    while (got_preds.len() as u64) < put && last_rx.elapsed() < QUIET {
        if let Ok(s) = tokio::time::timeout(Duration::from_millis(100), preds.recv_async()).await {
            let s = s.map_err(|e| anyhow!("{e}"))?;
            rx_ns.push(unix_now_ns());
            got_preds.push(Prediction::from_json(&s.payload().to_bytes())?);
            last_rx = Instant::now();
        }
    }
    drop(preds);
    drop(alerts);
    session.close().await.map_err(zerr)?;
    let (ws, is) = stop_pipeline(&mut p)?;
    let (windows, window_input_dropped, queue_dropped) = (ws.windows, ws.dropped + ws.input_dropped.values().sum::<u64>(), is.queue_dropped);
    let load = service_load(&pids, &start_stats, &cpu_end, &peak_rss, elapsed);
    let e2e: Vec<f64> = got_preds
        .iter()
        .zip(&rx_ns)
        .filter_map(|(p, rx)| p.timing.sample_rx_unix_ns.map(|s| (rx - s) as f64 / 1e6))
        .collect();
    let mean_batch = if got_preds.is_empty() { 0.0 } else { got_preds.iter().map(|p| p.timing.batch_size as f64).sum::<f64>() / got_preds.len() as f64 };
    let st = Step {
        robots,
        seconds: elapsed,
        windows,
        predictions: got_preds.len() as u64,
        windows_lost: windows.saturating_sub(got_preds.len() as u64),
        queue_dropped,
        window_input_dropped,
        e2e_ms: Dist::of(e2e),
        mean_batch,
        load,
    };
    Ok((st, got_preds, got_alerts, rx_ns))
}

/// The slip-onset run: `robots` simulated robots in real time for `seconds` through the onset model's own
/// windowing and inference services; slipping alerts and episode events scored as the metrics service does.
async fn onset_step(dir: &Path, spec: &Path, model: &Path, robots: u64, seconds: f64, transport: Transport) -> Result<(Step, Dist, temu_metrics::core::Summary)> {
    let task = temu_schemas::keys::Task::Onset;
    let mut p = start_pipeline_for(dir, spec, model, transport, None, task).await?;
    let session = open_retrying(&run_client(&p.addr, None, "temu-operator"), Duration::from_secs(20)).await?;
    let fifo = || zenoh::handlers::FifoChannel::new(1 << 16);
    let preds = session.declare_subscriber(keys::topic_selector(None, task.prediction_topic())).with(fifo()).await.map_err(zerr)?;
    let alerts = session.declare_subscriber(keys::topic_selector(None, task.alert_topic())).with(fifo()).await.map_err(zerr)?;
    let events = session.declare_subscriber(keys::topic_selector(None, Topic::Stream(temu_schemas::Stream::Events))).with(fifo()).await.map_err(zerr)?;
    crate::demo::wait_services(&session, &["window", "infer"], &mut [], &p.logs, Duration::from_secs(60)).await?;
    let ep = p.addr.endpoint();
    let ingest_args: Vec<String> = ["ingest", "--robots", &robots.to_string(), "--seed", "5", "--mode", "client", "--connect", &ep, "--no-multicast"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut ingest = crate::demo::spawn("ingest", &p.logs, &ingest_args)?;
    let pids = [("ingest", ingest.pid()), ("window", p.window.pid()), ("infer", p.infer.pid()), ("router", p.router.pid())];
    let start_stats: Vec<Option<(f64, f64)>> = pids.iter().map(|(_, pid)| proc_stat(*pid)).collect();
    let mut peak_rss = vec![0f64; pids.len()];
    let mut scorer = temu_metrics::core::Scorer::new(0.5);
    let intake = temu_runtime::Intake::new("bench: episode event dropped");
    let (mut n_preds, mut batch_sum) = (0u64, 0f64);
    let (mut e2e, mut alert_e2e) = (Vec::new(), Vec::new());
    let t0 = Instant::now();
    let end = t0 + Duration::from_secs_f64(seconds);
    let mut next_sample = Instant::now();
    let mut cpu_end: Vec<Option<(f64, f64)>> = vec![None; pids.len()];
    let mut stopped = false;
    // Once stopped: the windows the windowing service put, and when the last prediction came.
    let mut put: Option<u64> = None;
    let mut last_rx = Instant::now();
    loop {
        let now = Instant::now();
        if now >= next_sample {
            sample_peak_rss(&pids, &mut peak_rss);
            next_sample = now + Duration::from_millis(500);
        }
        if now >= end && !stopped {
            cpu_end = pids.iter().map(|(_, pid)| proc_stat(*pid)).collect();
            ingest.interrupt();
            ingest.wait(Duration::from_secs(30))?;
            stopped = true;
            // The windowing service puts what it holds; then every window's prediction, or `QUIET` without one.
            put = Some(stop_windowing(&mut p.window, &p.logs.join("window.summary.json"))?);
            last_rx = Instant::now();
        }
        if put.is_some_and(|put| n_preds >= put || last_rx.elapsed() >= QUIET) {
            break;
        }
        tokio::select! {
            s = preds.recv_async() => {
                let s = s.map_err(|e| anyhow!("{e}"))?;
                let rx = unix_now_ns();
                let pr = Prediction::from_json(&s.payload().to_bytes())?;
                n_preds += 1;
                last_rx = Instant::now();
                batch_sum += f64::from(pr.timing.batch_size);
                if let Some(t) = pr.timing.sample_rx_unix_ns {
                    e2e.push((rx - t) as f64 / 1e6);
                }
            }
            s = alerts.recv_async() => {
                let s = s.map_err(|e| anyhow!("{e}"))?;
                let rx = unix_now_ns();
                let a = temu_schemas::inference::SlippingAlert::from_json(&s.payload().to_bytes())?;
                if let Some(t) = a.timing.sample_rx_unix_ns {
                    alert_e2e.push((rx - t) as f64 / 1e6);
                }
                scorer.slipping(&a, rx);
            }
            s = events.recv_async() => {
                let s = s.map_err(|e| anyhow!("{e}"))?;
                scorer.tick(unix_now_ns());
                if let Some((robot, temu_schemas::Message::Event(ev))) = intake.sensor(s.key_expr().as_str(), &s.payload().to_bytes()) {
                    scorer.event(robot.as_str(), &ev);
                }
            }
            _ = tokio::time::sleep(Duration::from_millis(50)) => {}
        }
    }
    let elapsed = seconds;
    drop((preds, alerts, events));
    session.close().await.map_err(zerr)?;
    let (ws, is) = stop_pipeline(&mut p)?;
    let (windows, window_input_dropped, queue_dropped) = (ws.windows, ws.dropped + ws.input_dropped.values().sum::<u64>(), is.queue_dropped);
    let load = service_load(&pids, &start_stats, &cpu_end, &peak_rss, elapsed);
    scorer.finish();
    let st = Step {
        robots,
        seconds: elapsed,
        windows,
        predictions: n_preds,
        windows_lost: windows.saturating_sub(n_preds),
        queue_dropped,
        window_input_dropped,
        e2e_ms: Dist::of(e2e),
        mean_batch: if n_preds == 0 { 0.0 } else { batch_sum / n_preds as f64 },
        load,
    };
    Ok((st, Dist::of(alert_e2e), scorer.summary()))
}

/// Both models at once: the predictive pipeline of [`start_pipeline`] plus the slip-onset model's own windowing
/// and inference services on the same router, `robots` simulated robots in real time for `seconds`.
async fn both_step(
    dir: &Path,
    spec: &Path,
    model: &Path,
    onset_spec: &Path,
    onset_model: &Path,
    robots: u64,
    seconds: f64,
    transport: Transport,
) -> Result<BothBench> {
    use temu_schemas::keys::Task;
    let mut p = start_pipeline(dir, spec, model, transport, None).await?;
    let ep = p.addr.endpoint();
    let args = |v: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = v.iter().map(|s| s.to_string()).collect();
        v.extend(["--mode", "client", "--connect", &ep, "--no-multicast"].iter().map(|s| s.to_string()));
        v
    };
    let summary = |name: &str| p.logs.join(format!("{name}.summary.json")).display().to_string();
    let (os, om) = (onset_spec.display().to_string(), onset_model.display().to_string());
    let window_args = args(&["window", "--spec", &os, "--task", Task::Onset.name(), "--instance", "bench-onset", "--summary", &summary("window-onset")]);
    let mut window_onset = crate::demo::spawn("window-onset", &p.logs, &window_args)?;
    let mut infer_onset = crate::demo::spawn("infer-onset", &p.logs, &args(&["infer", "--model", &om, "--instance", "bench-onset", "--summary", &summary("infer-onset")]))?;
    let session = open_retrying(&run_client(&p.addr, None, "temu-operator"), Duration::from_secs(20)).await?;
    let fifo = || zenoh::handlers::FifoChannel::new(1 << 16);
    let tasks = [Task::Predictive, Task::Onset];
    let mut subs = Vec::new();
    for t in tasks {
        subs.push(session.declare_subscriber(keys::topic_selector(None, t.prediction_topic())).with(fifo()).await.map_err(zerr)?);
    }
    crate::demo::wait_services(&session, &["window", "infer", "window", "infer"], &mut [], &p.logs, Duration::from_secs(60)).await?;
    let ingest_args = args(&["ingest", "--robots", &robots.to_string(), "--seed", "3"]);
    let mut ingest = crate::demo::spawn("ingest", &p.logs, &ingest_args)?;
    let pids = [
        ("ingest", ingest.pid()),
        ("window", p.window.pid()),
        ("window-onset", window_onset.pid()),
        ("infer", p.infer.pid()),
        ("infer-onset", infer_onset.pid()),
        ("router", p.router.pid()),
    ];
    let start_stats: Vec<Option<(f64, f64)>> = pids.iter().map(|(_, pid)| proc_stat(*pid)).collect();
    let mut peak_rss = vec![0f64; pids.len()];
    // Per model: predictions, the sum of their batch sizes, end to end (ms).
    let mut got: Vec<(u64, f64, Vec<f64>)> = vec![(0, 0.0, Vec::new()); tasks.len()];
    let take = |got: &mut Vec<(u64, f64, Vec<f64>)>, i: usize, s: zenoh::sample::Sample| -> Result<()> {
        let rx = unix_now_ns();
        let pr = Prediction::from_json(&s.payload().to_bytes())?;
        got[i].0 += 1;
        got[i].1 += f64::from(pr.timing.batch_size);
        if let Some(t) = pr.timing.sample_rx_unix_ns {
            got[i].2.push((rx - t) as f64 / 1e6);
        }
        Ok(())
    };
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut next_sample = Instant::now();
    loop {
        let now = Instant::now();
        if now >= next_sample {
            sample_peak_rss(&pids, &mut peak_rss);
            next_sample = now + Duration::from_millis(500);
        }
        if now >= end {
            break;
        }
        tokio::select! {
            s = subs[0].recv_async() => take(&mut got, 0, s.map_err(|e| anyhow!("{e}"))?)?,
            s = subs[1].recv_async() => take(&mut got, 1, s.map_err(|e| anyhow!("{e}"))?)?,
            _ = tokio::time::sleep(Duration::from_millis(50)) => {}
        }
    }
    let cpu_end: Vec<Option<(f64, f64)>> = pids.iter().map(|(_, pid)| proc_stat(*pid)).collect();
    // Stop the source, then the windowing services (they put what they hold), and wait for the prediction of
    // every window they put — under this load the pipeline can run seconds behind — until none has come for
    // `QUIET`: what is still missing then is lost, not late.
    ingest.interrupt();
    ingest.wait(Duration::from_secs(30))?;
    let onset_put = stop_windowing(&mut window_onset, &p.logs.join("window-onset.summary.json"))?;
    let put: [u64; 2] = [stop_windowing(&mut p.window, &p.logs.join("window.summary.json"))?, onset_put];
    let mut last_rx = Instant::now();
    while (got[0].0 < put[0] || got[1].0 < put[1]) && last_rx.elapsed() < QUIET {
        tokio::select! {
            s = subs[0].recv_async() => { take(&mut got, 0, s.map_err(|e| anyhow!("{e}"))?)?; last_rx = Instant::now(); }
            s = subs[1].recv_async() => { take(&mut got, 1, s.map_err(|e| anyhow!("{e}"))?)?; last_rx = Instant::now(); }
            _ = tokio::time::sleep(Duration::from_millis(100)) => {}
        }
    }
    infer_onset.interrupt();
    infer_onset.wait(Duration::from_secs(30))?;
    let (ws, is) = stop_pipeline(&mut p)?;
    for (i, sub) in subs.iter().enumerate() {
        while let Ok(Some(s)) = sub.try_recv() {
            take(&mut got, i, s)?;
        }
    }
    drop(subs);
    session.close().await.map_err(zerr)?;
    let (ows, ois): (temu_windower::WindowerSummary, temu_infer::InferSummary) =
        (read_summary(&p.logs.join("window-onset.summary.json"))?, read_summary(&p.logs.join("infer-onset.summary.json"))?);
    let load = service_load(&pids, &start_stats, &cpu_end, &peak_rss, seconds);
    let models = [("predictive", ws, is), ("onset", ows, ois)]
        .into_iter()
        .zip(got)
        .map(|((name, w, inf), (n, batch_sum, e2e))| {
            eprintln!(
                "both models: {name}: {} windows put, {} inferred, {} predictions published, {n} received here; transports closed: windowing {}, inference {}",
                w.windows, inf.windows, inf.predictions, w.transports_closed, inf.transports_closed
            );
            let step = Step {
                robots,
                seconds,
                windows: w.windows,
                predictions: n,
                windows_lost: w.windows.saturating_sub(n),
                queue_dropped: inf.queue_dropped,
                window_input_dropped: w.dropped + w.input_dropped.values().sum::<u64>(),
                e2e_ms: Dist::of(e2e),
                mean_batch: if n == 0 { 0.0 } else { batch_sum / n as f64 },
                load: Vec::new(),
            };
            (name.to_string(), step)
        })
        .collect();
    Ok(BothBench { robots, seconds, transport, models, load })
}

/// A window of `spec` from one simulated episode (the `nth` it emits), for payload sizes and in-process costs.
fn sample_window(spec: &temu_schemas::window::WindowSpec, nth: usize) -> Result<temu_schemas::window::Window> {
    let sim = temu_sim::Simulator::new(temu_sim::SimConfig::default(), 0, 0)?;
    let plan = sim.plans().next().expect("plans");
    let ep = sim.generate(&plan);
    let mut st = temu_window::Streamer::new(spec.clone()).map_err(|e| anyhow!("{e}"))?;
    let mut out = Vec::new();
    for m in &ep.messages {
        st.push(m, &mut out);
    }
    out.into_iter().nth(nth).context("the episode made too few windows")
}

/// Bare ONNX Runtime on one prepared window, batch 1 (the first 10 runs are warm-up), µs.
fn bare_ort_us(model: &mut temu_infer::model::Model, prepared: &temu_infer::model::Prepared, quick: bool) -> Result<Dist> {
    let mut ort = Vec::new();
    for i in 0..if quick { 100 } else { 500 } {
        let t = Instant::now();
        std::hint::black_box(model.run(&[prepared])?);
        if i >= 10 {
            ort.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    Ok(Dist::of(ort))
}

/// Bare ONNX Runtime on one prepared window, one run every `gap` with the
/// thread asleep in between (as the inference service runs at a robot
/// fleet's window rate), µs; the first 3 runs are warm-up.
fn ort_at_cadence_us(model: &mut temu_infer::model::Model, prepared: &temu_infer::model::Prepared, gap: Duration, runs: usize) -> Result<Dist> {
    let mut ort = Vec::new();
    for i in 0..runs + 3 {
        std::thread::sleep(gap);
        let t = Instant::now();
        std::hint::black_box(model.run(&[prepared])?);
        if i >= 3 {
            ort.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    Ok(Dist::of(ort))
}

/// Each process's resident memory now, into its running peak (MB).
fn sample_peak_rss(pids: &[(&str, u32)], peak_rss: &mut [f64]) {
    for (i, (_, pid)) in pids.iter().enumerate() {
        if let Some((_, rss)) = proc_stat(*pid) {
            peak_rss[i] = peak_rss[i].max(rss);
        }
    }
}

/// Mean CPU over the step (from the processes' CPU times at its start and end) and peak RSS per process.
fn service_load(
    pids: &[(&str, u32)],
    start: &[Option<(f64, f64)>],
    end: &[Option<(f64, f64)>],
    peak_rss: &[f64],
    elapsed: f64,
) -> Vec<ServiceLoad> {
    pids.iter()
        .enumerate()
        .map(|(i, (name, _))| {
            let cpu = match (start[i], end[i]) {
                (Some(a), Some(b)) => 100.0 * (b.0 - a.0) / elapsed,
                _ => f64::NAN,
            };
            ServiceLoad { service: name.to_string(), cpu_pct: cpu, rss_mb: peak_rss[i] }
        })
        .collect()
}

/// How long a step waits, after the source and the windowing services have stopped, for a prediction before what
/// is still missing counts as lost: under load the pipeline runs seconds behind.
const QUIET: Duration = Duration::from_secs(15);

/// Stops a windowing service (it puts the windows of what it holds) and reads how many windows it put.
fn stop_windowing(window: &mut Proc, summary: &Path) -> Result<u64> {
    window.interrupt();
    window.wait(Duration::from_secs(30))?;
    Ok(read_summary::<temu_windower::WindowerSummary>(summary)?.windows)
}

/// Stops the pipeline; the windowing and inference services' summary files
/// (a summary that is missing, or lacks a figure, is an error: never a 0).
fn stop_pipeline(p: &mut Pipeline) -> Result<(temu_windower::WindowerSummary, temu_infer::InferSummary)> {
    // Upstream first: a window put while the windowing service stops still finds its inference service.
    p.window.interrupt();
    p.window.wait(Duration::from_secs(30))?;
    p.infer.interrupt();
    p.infer.wait(Duration::from_secs(30))?;
    p.router.interrupt();
    let _ = p.router.wait(Duration::from_secs(10));
    Ok((read_summary(&p.logs.join("window.summary.json"))?, read_summary(&p.logs.join("infer.summary.json"))?))
}

/// Opens a session, retrying until the router accepts it (a QUIC listener has no TCP port to probe).
async fn open_retrying(cfg: &ZenohConfig, timeout: Duration) -> Result<zenoh::Session> {
    let deadline = Instant::now() + timeout;
    loop {
        match cfg.open().await {
            Ok(s) => return Ok(s),
            Err(e) if Instant::now() >= deadline => return Err(e),
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// Runs the whole pipeline part.
pub async fn run(dir: &Path, quick: bool, transport: Transport) -> Result<PipelineBench> {
    let model_path = PathBuf::from(temu_infer::DEFAULT_MODEL);
    anyhow::ensure!(model_path.is_file(), "{} not found: run `temu bench` from the repository root", model_path.display());
    temu_infer::ortlib::init(None)?;
    let mut model = temu_infer::model::Model::load(&model_path, 1)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let spec = dir.join("spec.json");
    std::fs::write(&spec, model.info.spec.to_json())?;

    // A real window of the model's spec, for the payload size and the decode cost.
    let window = sample_window(&model.info.spec, 40)?;
    let wbytes = temu_schemas::window::encode_window(&window);
    let mut dec = Vec::new();
    for _ in 0..if quick { 50 } else { 300 } {
        let t = Instant::now();
        std::hint::black_box(temu_schemas::window::decode_window(&wbytes)?);
        dec.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let (prepared, _) = temu_infer::prepare::prepare(&model.info, &window).map_err(|e| anyhow!("{e}"))?;
    let ort = bare_ort_us(&mut model, &prepared, quick)?;
    // The latency run's cadence: 4 robots, one window per hop each.
    let cadence = Duration::from_nanos(u64::try_from(model.info.spec.hop_ns / 4).unwrap_or(62_500_000));
    let ort_cadence = ort_at_cadence_us(&mut model, &prepared, cadence, if quick { 30 } else { 100 })?;
    // A prediction as the service publishes it, for the prediction hop's payload size.
    let out = model.run(&[&prepared])?.remove(0);
    let prediction = Prediction {
        format: temu_schemas::inference::PREDICTION_FORMAT.into(),
        version: temu_schemas::inference::INFERENCE_MESSAGE_VERSION,
        robot: "r0".into(),
        episode: Some(0),
        phase: Some(temu_schemas::messages::Phase::Pose),
        window_end_ns: window.end_ns,
        spec_id: window.spec_id.clone(),
        model: model.info.id.clone(),
        p_slip: out.p_slip,
        probes: model.info.modalities.iter().cloned().zip(out.probes).collect(),
        degraded: Vec::new(),
        reference_found: window.reference_found,
        timing: temu_schemas::inference::Timing {
            sample_stamp_ns: Some(window.end_ns),
            sample_rx_unix_ns: Some(unix_now_ns()),
            window_tx_unix_ns: Some(unix_now_ns()),
            window_rx_unix_ns: unix_now_ns(),
            infer_start_unix_ns: unix_now_ns(),
            infer_end_unix_ns: unix_now_ns(),
            batch_size: 1,
        },
        published_unix_ns: unix_now_ns(),
    }
    .to_json()
    .len();
    drop(model);

    // Floors through a router in this process, over the pipeline's transport.
    let addr = RouterAddr::new(transport, dir)?;
    let router = addr.router().open().await?;
    // Payload sizes as the pipeline's own encoders produce them.
    use temu_schemas::{wire::encoded_len, ImageEncoding, ImageFrame, Message};
    let ft_batch = 10 * encoded_len(&Message::ForceTorque(Default::default()));
    let frame = ImageFrame { header: Default::default(), width: 32, height: 32, encoding: ImageEncoding::Rgb8, data: vec![0; 32 * 32 * 3] };
    let tactile = encoded_len(&Message::Tactile(frame));
    let sizes = [
        ("small message", 64, false),
        ("F/T batch (10 readings)", ft_batch, false),
        ("tactile frame 32×32", tactile, false),
        ("window (default model)", wbytes.len(), true),
        ("prediction (JSON)", prediction, false),
    ];
    let rounds = if quick { 50 } else { 300 };
    let mut floors = zenoh_floors(&addr.client(), &addr.client(), &sizes, rounds, None).await?;
    // The latency run's two hops with both sides idle in between, one round per `cadence` (as ORT at cadence).
    let at_cadence = [("window (default model)", wbytes.len(), true), ("prediction (JSON)", prediction, false)];
    for mut f in zenoh_floors(&addr.client(), &addr.client(), &at_cadence, if quick { 30 } else { 100 }, Some(cadence)).await? {
        f.what = format!("{}, {CADENCE_NOTE}", f.what);
        floors.push(f);
    }
    // The window over the socket (both clients with shared memory off: what a subscriber on another host
    // gets), as u8 and at its f32 size (window encoding version 1), for the same-run comparison.
    let no_shm = || ZenohConfig { shared_memory: Some(false), ..addr.client() };
    let f32_len = temu_schemas::window::encode_window(&window.to_f32()).len();
    let tcp = [("window (default model), shared memory off", wbytes.len(), false), ("window as f32 (encoding version 1), shared memory off", f32_len, false)];
    floors.extend(zenoh_floors(&no_shm(), &no_shm(), &tcp, rounds, None).await?);
    router.close().await.map_err(zerr)?;
    // The same floors with mTLS over QUIC (the secure profile's links; no access control here).
    let secure = Secure::make(dir, 4)?;
    let qaddr = RouterAddr::Quic(free_port()?);
    let router = ZenohConfig { tls: Some(secure.identity("temu-router")), ..qaddr.router() }.open().await?;
    let (a, b) = (run_client(&qaddr, Some(&secure), "temu-window"), run_client(&qaddr, Some(&secure), "temu-infer"));
    drop(open_retrying(&a, Duration::from_secs(20)).await?.close().await);
    for mut f in zenoh_floors(&a, &b, &sizes, rounds, None).await? {
        f.what = format!("{} (mTLS, QUIC)", f.what);
        floors.push(f);
    }
    router.close().await.map_err(zerr)?;

    // Latency run (4 robots) — also the first capacity step — then the capacity steps.
    let counts: Vec<u64> = if quick { vec![4, 16] } else { vec![4, 8, 16, 32, 48, 64] };
    let secs = if quick { 8.0 } else { 30.0 };
    let mut steps = Vec::new();
    let mut stages_ms = Vec::new();
    let mut enc = Vec::new();
    let mut n_alerts = 0;
    let mut secure_step = None;
    for (i, &robots) in counts.iter().enumerate() {
        let (st, preds, alerts, rx) = step(&dir.join(format!("step-{robots}")), &spec, &model_path, robots, secs, transport, None).await?;
        eprintln!(
            "capacity: {robots} robots: {} windows, {} predictions, {} lost, e2e p99 {:.1} ms",
            st.windows, st.predictions, st.windows_lost, st.e2e_ms.p99
        );
        if i == 0 {
            let ms = |a: Option<i64>, b: Option<i64>| Some((b? - a?) as f64 / 1e6);
            let col = |f: &dyn Fn(&Prediction, i64) -> Option<f64>| Dist::of(preds.iter().zip(&rx).filter_map(|(p, r)| f(p, *r)).collect());
            stages_ms.push((
                "sensor wait (sensor time: completing sample − window end)".to_string(),
                col(&|p, _| p.timing.sample_stamp_ns.map(|st| (st - p.window_end_ns) as f64 / 1e6)),
            ));
            stages_ms.push(("window: assembly + encode + put".to_string(), col(&|p, _| ms(p.timing.sample_rx_unix_ns, p.timing.window_tx_unix_ns))));
            stages_ms.push(("transport: windower → infer".to_string(), col(&|p, _| ms(p.timing.window_tx_unix_ns, Some(p.timing.window_rx_unix_ns)))));
            stages_ms.push(("queue + batching".to_string(), col(&|p, _| ms(Some(p.timing.window_rx_unix_ns), Some(p.timing.infer_start_unix_ns)))));
            stages_ms.push(("inference (decode, prepare, ORT batch)".to_string(), col(&|p, _| ms(Some(p.timing.infer_start_unix_ns), Some(p.timing.infer_end_unix_ns)))));
            stages_ms.push(("publish (encode + put)".to_string(), col(&|p, _| ms(Some(p.timing.infer_end_unix_ns), Some(p.published_unix_ns)))));
            stages_ms.push(("transport: infer → subscriber".to_string(), col(&|p, r| ms(Some(p.published_unix_ns), Some(r)))));
            stages_ms.push(("prediction end to end".to_string(), col(&|p, r| ms(p.timing.sample_rx_unix_ns, Some(r)))));
            stages_ms.push((
                "alert end to end".to_string(),
                Dist::of(alerts.iter().filter_map(|(a, r)| a.timing.sample_rx_unix_ns.map(|s| (r - s) as f64 / 1e6)).collect()),
            ));
            n_alerts = alerts.len();
            for p in preds.iter().take(500) {
                let t = Instant::now();
                std::hint::black_box(p.to_json());
                enc.push(t.elapsed().as_secs_f64() * 1e6);
            }
        }
        let lost = st.windows_lost + st.queue_dropped;
        steps.push(st);
        if i == 0 {
            // The latency run again under the secure profile (mTLS over QUIC + the fleet's access control).
            let (sst, _, _, _) = step(&dir.join(format!("step-{robots}-secure")), &spec, &model_path, robots, secs, transport, Some(&secure)).await?;
            eprintln!("secure profile: {robots} robots: {} predictions, e2e p99 {:.1} ms", sst.predictions, sst.e2e_ms.p99);
            secure_step = Some(sst);
        }
        if lost > 0 && !quick && robots >= 32 {
            break; // past the knee
        }
    }
    let onset = onset_part(dir, quick, transport).await?;
    let both = match &onset {
        None => None,
        Some(_) => Some(both_models(dir, quick, transport).await?),
    };
    Ok(PipelineBench {
        transport,
        floors,
        onset,
        both,
        ort_us: ort,
        ort_cadence_us: ort_cadence,
        ort_cadence_ms: cadence.as_secs_f64() * 1e3,
        window_bytes: wbytes.len(),
        stages_ms,
        decode_window_us: Dist::of(dec),
        encode_prediction_us: Dist::of(enc),
        alerts: n_alerts,
        steps,
        secure_step,
    })
}

/// The both-models step (32 robots, 60 s; `quick`: 8 robots, 8 s), the services' logs under `dir/both-N/logs`.
pub async fn both_models(dir: &Path, quick: bool, transport: Transport) -> Result<BothBench> {
    let (model_path, onset_path) = (PathBuf::from(temu_infer::DEFAULT_MODEL), PathBuf::from(temu_infer::ONSET_MODEL));
    for m in [&model_path, &onset_path] {
        anyhow::ensure!(m.is_file(), "{} not found: run `temu bench` from the repository root", m.display());
    }
    temu_infer::ortlib::init(None)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (spec, onset_spec) = (dir.join("spec.json"), dir.join("onset-spec.json"));
    for (m, path) in [(&model_path, &spec), (&onset_path, &onset_spec)] {
        let info = temu_infer::model::Model::load(m, 1)?.info;
        std::fs::write(path, info.spec.to_json())?;
    }
    let (robots, secs) = if quick { (8, 8.0) } else { (32, 60.0) };
    let b = both_step(&dir.join(format!("both-{robots}")), &spec, &model_path, &onset_spec, &onset_path, robots, secs, transport).await?;
    for (name, st) in &b.models {
        eprintln!("both models: {robots} robots: {name}: {} windows, {} predictions, {} lost, {} queue dropped", st.windows, st.predictions, st.windows_lost, st.queue_dropped);
    }
    Ok(b)
}

/// The slip-onset model's part: its floors (bare ORT, raw Zenoh at its window's and prediction's sizes) and
/// its pipeline run. `None` when the model is not shipped.
async fn onset_part(dir: &Path, quick: bool, transport: Transport) -> Result<Option<OnsetBench>> {
    let model_path = PathBuf::from(temu_infer::ONSET_MODEL);
    if !model_path.is_file() {
        eprintln!("{} not found: no slip-onset rows", model_path.display());
        return Ok(None);
    }
    let mut model = temu_infer::model::Model::load(&model_path, 1)?;
    let spec = dir.join("onset-spec.json");
    std::fs::write(&spec, model.info.spec.to_json())?;
    let window = sample_window(&model.info.spec, 400)?;
    let wbytes = temu_schemas::window::encode_window(&window).len();
    let (prepared, _) = temu_infer::prepare::prepare(&model.info, &window).map_err(|e| anyhow!("{e}"))?;
    let ort = bare_ort_us(&mut model, &prepared, quick)?;
    drop(model);
    let addr = RouterAddr::new(transport, dir)?;
    let router = addr.router().open().await?;
    let sizes = [("onset window", wbytes, true), ("onset prediction (JSON)", 700, false)];
    let floors = zenoh_floors(&addr.client(), &addr.client(), &sizes, if quick { 50 } else { 300 }, None).await?;
    router.close().await.map_err(zerr)?;
    let (robots, secs) = if quick { (4, 30.0) } else { (16, 60.0) };
    let (step, alert_e2e, summary) = onset_step(&dir.join(format!("onset-{robots}")), &spec, &model_path, robots, secs, transport).await?;
    eprintln!(
        "onset: {robots} robots: {} windows, {} predictions, {} lost, {} slipping alerts",
        step.windows, step.predictions, step.windows_lost, summary.slipping_alerts
    );
    Ok(Some(OnsetBench {
        step,
        ort_us: ort,
        window_bytes: wbytes,
        window_floor_us: floors[0].half_rtt_us,
        prediction_floor_us: floors[1].half_rtt_us,
        alert_e2e_ms: alert_e2e,
        scores: summary.onset.unwrap_or_default(),
        slipping_alerts: summary.slipping_alerts,
    }))
}

/// Markdown for the pipeline part.
pub fn markdown(b: &PipelineBench) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "Every process reached the router over {} (the secure rows: mTLS over QUIC).\n\n### Floors (measured in this run)\n\n| floor | bytes | p50 | p99 | max |\n|---|---:|---:|---:|---:|",
        b.transport.describe()
    );
    for f in &b.floors {
        let d = f.half_rtt_us;
        let _ = writeln!(o, "| raw Zenoh half round trip via the router: {} | {} | {:.0} µs | {:.0} µs | {:.0} µs |", f.what, f.bytes, d.p50, d.p99, d.max);
    }
    let d = b.ort_us;
    let _ = writeln!(o, "| bare ONNX Runtime, default model, 1 window, 1 thread | {} | {:.0} µs | {:.0} µs | {:.0} µs |", b.window_bytes, d.p50, d.p99, d.max);
    let d = b.ort_cadence_us;
    let _ = writeln!(
        o,
        "| bare ONNX Runtime, the same, one run every {:.1} ms (the latency run's cadence), idle in between | {} | {:.0} µs | {:.0} µs | {:.0} µs |",
        b.ort_cadence_ms, b.window_bytes, d.p50, d.p99, d.max
    );
    let _ = writeln!(o, "\n### Pipeline latency per stage (4 robots, real time)\n\n| stage | n | p50 ms | p99 ms | max ms |\n|---|---:|---:|---:|---:|");
    for (name, d) in &b.stages_ms {
        let _ = writeln!(o, "| {name} | {} | {:.2} | {:.2} | {:.2} |", d.n, d.p50, d.p99, d.max);
    }
    let _ = writeln!(o, "| window decode (in-process) | {} | {:.3} | {:.3} | {:.3} |", b.decode_window_us.n, b.decode_window_us.p50 / 1e3, b.decode_window_us.p99 / 1e3, b.decode_window_us.max / 1e3);
    let _ = writeln!(o, "| prediction JSON encode (in-process) | {} | {:.4} | {:.4} | {:.4} |", b.encode_prediction_us.n, b.encode_prediction_us.p50 / 1e3, b.encode_prediction_us.p99 / 1e3, b.encode_prediction_us.max / 1e3);
    // Ratio: pipeline end to end vs the floors it cannot beat: the window hop, the prediction hop, ORT.
    let floor = |what: &str| b.floors.iter().find(|f| f.what.starts_with(what)).map(|f| f.half_rtt_us);
    let floor_at_cadence = |what: &str| b.floors.iter().find(|f| f.what.starts_with(what) && f.what.ends_with(CADENCE_NOTE)).map(|f| f.half_rtt_us);
    if let (Some(w), Some(p)) = (floor("window"), floor("prediction")) {
        let e2e = b.stages_ms.iter().find(|(n, _)| n == "prediction end to end").map(|(_, d)| *d).unwrap_or_default();
        let f50 = (w.p50 + p.p50 + b.ort_us.p50) / 1e3;
        let f99 = (w.p99 + p.p99 + b.ort_us.p99) / 1e3;
        let _ = writeln!(
            o,
            "\nEnd to end (last sample at the windower → prediction at a subscriber): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms; \
             floor (window hop + prediction hop + bare ORT): p50 {f50:.2} ms, p99 {f99:.2} ms → the pipeline adds {:.0} % at p50, {:.0} % at p99. \
             Alerts take the prediction's path ({} alerts in the run).",
            e2e.p50,
            e2e.p99,
            e2e.max,
            100.0 * (e2e.p50 / f50 - 1.0),
            100.0 * (e2e.p99 / f99 - 1.0),
            b.alerts
        );
        let (c50, c99) = ((w.p50 + p.p50 + b.ort_cadence_us.p50) / 1e3, (w.p99 + p.p99 + b.ort_cadence_us.p99) / 1e3);
        let _ = writeln!(
            o,
            "\nAgainst the floor with ORT at the service's cadence (one run every {:.1} ms, idle in between — what a single window costs ORT \
             when it comes alone): p50 {c50:.2} ms, p99 {c99:.2} ms → the pipeline adds {:.0} % at p50, {:.0} % at p99.",
            b.ort_cadence_ms,
            100.0 * (e2e.p50 / c50 - 1.0),
            100.0 * (e2e.p99 / c99 - 1.0)
        );
        if let (Some(wc), Some(pc)) = (floor_at_cadence("window"), floor_at_cadence("prediction")) {
            let (k50, k99) = ((wc.p50 + pc.p50 + b.ort_cadence_us.p50) / 1e3, (wc.p99 + pc.p99 + b.ort_cadence_us.p99) / 1e3);
            let _ = writeln!(
                o,
                "\nAgainst the floor with the two hops and ORT all at the service's cadence (each one round every {:.1} ms, both sides \
                 idle in between, as the latency run's messages come): p50 {k50:.2} ms, p99 {k99:.2} ms → the pipeline adds {:.0} % at \
                 p50, {:.0} % at p99.",
                b.ort_cadence_ms,
                100.0 * (e2e.p50 / k50 - 1.0),
                100.0 * (e2e.p99 / k99 - 1.0)
            );
        }
    }
    if let (Some(sec), Some(plain)) = (&b.secure_step, b.steps.first()) {
        let (a, c) = (plain.e2e_ms, sec.e2e_ms);
        let _ = writeln!(
            o,
            "\nSecure profile (mTLS over QUIC, the fleet's access control), {} robots, {:.0} s: {} predictions ({} windows, {} lost); \
             end to end p50 {:.2} ms, p99 {:.2} ms vs {:.2} / {:.2} ms over {} in the same run ({:+.0} % at p50, {:+.0} % at p99).",
            sec.robots,
            sec.seconds,
            sec.predictions,
            sec.windows,
            sec.windows_lost,
            c.p50,
            c.p99,
            a.p50,
            a.p99,
            b.transport.describe(),
            100.0 * (c.p50 / a.p50 - 1.0),
            100.0 * (c.p99 / a.p99 - 1.0)
        );
    }
    if let Some(on) = &b.onset {
        let sc = &on.scores;
        let l = &sc.onset_to_alert_ms;
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1} %", 100.0 * v));
        let floor99 = (on.window_floor_us.p99 + on.prediction_floor_us.p99 + on.ort_us.p99) / 1e3;
        let floor50 = (on.window_floor_us.p50 + on.prediction_floor_us.p50 + on.ort_us.p50) / 1e3;
        let s = &on.step;
        let _ = writeln!(
            o,
            "\n### Slip onset → slipping alert (the slip-onset model, its own services, {} robots, real time, {:.0} s)\n\n\
             | figure | value |\n|---|---|\n\
             | slip episodes detected during the slip | {} of {} ({}) |\n\
             | stable episodes with a slipping alert | {} ({} false alarms in {} stable episodes, {} per episode) |\n\
             | alerts before the onset (unstable episodes) | {} |\n\
             | onset → alert at the subscriber, ms (n {}) | p50 {} · p99 {} · max {} |\n\
             | of it, sensor time onset → completing sample, ms | p50 {} · p99 {} · max {} |\n\
             | pipeline part: last sample at the windower → slipping alert here, ms (n {}) | p50 {:.2} · p99 {:.2} · max {:.2} |\n\
             | its floor: raw Zenoh window hop ({} B) + prediction hop + bare ORT (onset model), ms | p50 {floor50:.2} · p99 {floor99:.2} → ratio at p99 {:.2} |\n\
             | every onset window: last sample at the windower → prediction here, ms (n {}) | p50 {:.2} · p99 {:.2} · max {:.2} → ratio to the floor at p99 {:.2} |\n\
             | onset windows / predictions / lost / queue dropped / windower input drops | {} / {} / {} / {} / {} |\n\
             | CPU % (ingest / window / infer / router) | {} |",
            s.robots,
            s.seconds,
            sc.detected,
            sc.unstable_episodes,
            pct(sc.detection_rate),
            pct(sc.stable_episodes_alerted),
            sc.false_alarms,
            sc.stable_episodes,
            f(sc.false_alarms_per_stable_episode),
            sc.before_onset,
            l.n,
            f(l.p50),
            f(l.p99),
            f(l.max),
            f(sc.onset_to_sample_ms.p50),
            f(sc.onset_to_sample_ms.p99),
            f(sc.onset_to_sample_ms.max),
            on.alert_e2e_ms.n,
            on.alert_e2e_ms.p50,
            on.alert_e2e_ms.p99,
            on.alert_e2e_ms.max,
            on.window_bytes,
            on.alert_e2e_ms.p99 / floor99,
            s.e2e_ms.n,
            s.e2e_ms.p50,
            s.e2e_ms.p99,
            s.e2e_ms.max,
            s.e2e_ms.p99 / floor99,
            s.windows,
            s.predictions,
            s.windows_lost,
            s.queue_dropped,
            s.window_input_dropped,
            s.load.iter().map(|l| format!("{:.0}", l.cpu_pct)).collect::<Vec<_>>().join(" / "),
        );
    }
    if let Some(both) = &b.both {
        o.push_str(&both_markdown(both));
    }
    let _ = writeln!(
        o,
        "\n### Capacity (simulated robots at PoseIt rates, real time)\n\n| robots | s | windows | predictions | lost | queue dropped | windower input drops | e2e p50 ms | e2e p99 ms | mean batch | CPU % (ingest / window / infer / router) | RSS MB (ingest / window / infer / router) |\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"
    );
    for s in &b.steps {
        let cpu: Vec<String> = s.load.iter().map(|l| format!("{:.0}", l.cpu_pct)).collect();
        let rss: Vec<String> = s.load.iter().map(|l| format!("{:.0}", l.rss_mb)).collect();
        let _ = writeln!(
            o,
            "| {} | {:.0} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.2} | {} | {} |",
            s.robots,
            s.seconds,
            s.windows,
            s.predictions,
            s.windows_lost,
            s.queue_dropped,
            s.window_input_dropped,
            s.e2e_ms.p50,
            s.e2e_ms.p99,
            s.mean_batch,
            cpu.join(" / "),
            rss.join(" / ")
        );
    }
    o
}

/// Markdown for the both-models step.
pub fn both_markdown(both: &BothBench) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "\n### Both models at once ({} robots, real time, {:.0} s, over {}; each model its own windowing and inference service, as `temu demo` runs them)\n\n\
         | model | windows | predictions | lost | queue dropped | windower input drops | e2e p50 ms | e2e p99 ms | mean batch |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        both.robots,
        both.seconds,
        both.transport.describe()
    );
    for (name, s) in &both.models {
        let _ = writeln!(
            o,
            "| {name} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {:.2} |",
            s.windows, s.predictions, s.windows_lost, s.queue_dropped, s.window_input_dropped, s.e2e_ms.p50, s.e2e_ms.p99, s.mean_batch
        );
    }
    let names: Vec<&str> = both.load.iter().map(|l| l.service.as_str()).collect();
    let cpu: Vec<String> = both.load.iter().map(|l| format!("{:.0}", l.cpu_pct)).collect();
    let rss: Vec<String> = both.load.iter().map(|l| format!("{:.0}", l.rss_mb)).collect();
    let _ = writeln!(o, "\nCPU % ({}): {}; peak RSS MB: {}.", names.join(" / "), cpu.join(" / "), rss.join(" / "));
    o
}
