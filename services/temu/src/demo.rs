//! `temu demo`: the whole pipeline on the simulator, as independent processes
//! over Zenoh on this machine.
//!
//! router → `temu window` (the model's spec), `temu infer` (the model), the
//! same pair for the slip-onset model (`--task onset`, unless `--no-onset`),
//! `temu metrics` (Rerun file, Prometheus, summary), `temu record` (archive)
//! → once every service is up (liveliness), `temu ingest` (simulated
//! robots, real time). Alerts print live; after `--duration` seconds the
//! demo stops ingest, lets the pipeline drain, stops the services with
//! SIGINT (each shuts down cleanly) and prints the metrics table. Logs of
//! every process go to `<out>/logs/`.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use temu_runtime::{free_port, zerr, Mode, ZenohConfig};
use temu_schemas::inference::SlipAlert;
use temu_schemas::keys::{self, Topic};

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Simulated robots.
    #[arg(long, default_value_t = 8)]
    pub robots: u64,
    /// Seconds of (real-time) simulation before stopping.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Simulation seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Speed-up of the simulated clock (1 = real time).
    #[arg(long, default_value_t = 1.0)]
    pub rate: f64,
    /// Model (default: the shipped one).
    #[arg(long, default_value = temu_infer::DEFAULT_MODEL)]
    pub model: PathBuf,
    /// The slip-onset model, served beside the predictive one by its own
    /// windowing and inference services (`--task onset`); its `slipping`
    /// alerts print live and the onset → alert table at the end.
    #[arg(long, default_value = temu_infer::ONSET_MODEL)]
    pub onset_model: PathBuf,
    /// Serve the predictive model alone.
    #[arg(long)]
    pub no_onset: bool,
    /// Output folder (default out/demo-<unix time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Stream to a live Rerun viewer (URL; default rerun+http://127.0.0.1:9876/proxy) instead of the .rrd file.
    #[arg(long, num_args = 0..=1, default_missing_value = "rerun+http://127.0.0.1:9876/proxy", value_name = "URL")]
    pub rerun_connect: Option<String>,
    /// No Rerun recording at all (the metrics service without its viewer output).
    #[arg(long, conflicts_with = "rerun_connect")]
    pub no_rerun: bool,
    /// Do not record the sensor streams.
    #[arg(long)]
    pub no_record: bool,
    /// The secure profile: a fleet CA and identities made in `<out>/fleet`, the router on an mTLS QUIC
    /// listener with the fleet's access control, every process joining with its own identity.
    #[arg(long)]
    pub secure: bool,
    /// How the processes reach the router on this machine: `unix` (a Unix-domain socket in `<out>`, as services
    /// on a router's own host should connect) or `tcp` (loopback TCP, as a service on another host would;
    /// loopback's 64 KiB segments can stall a busy link, README "On a robot network"). `--secure` is QUIC.
    #[arg(long, value_enum, default_value_t = Transport::Unix)]
    pub transport: Transport,
    /// Publish (and record) the simulated frames as JPEG at this quality (1..=100).
    #[arg(long, value_name = "QUALITY", value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg_quality: Option<u8>,
    /// Replay this archive (at `--rate`, with its recorded timing) instead of
    /// simulating robots; the run lasts until the replay has published
    /// everything (`--duration` still bounds it). `--robots`, `--seed` and
    /// `--jpeg-quality` do not apply.
    #[arg(long, value_name = "ARCHIVE")]
    pub replay: Option<PathBuf>,
    /// The publishers' QoS profile (ingest, or replay): `realtime` (the
    /// default: image frames may be dropped under congestion) or `lossless`
    /// (every frame delivered, the publisher held back instead).
    #[arg(long, value_parser = temu_replay::cli::parse_qos, value_name = "PROFILE")]
    pub qos: Option<temu_runtime::qos::QosProfile>,
    /// Sample every process's resident memory (all of it, private, shared)
    /// and CPU time every 10 s into this CSV
    /// (`elapsed_s,process,rss_mb,private_mb,shmem_mb,cpu_s`), and print at
    /// the end each one's growth and trend after the warm-up (a soak:
    /// `--duration 1800 --rss-log F`); the Zenoh shared-memory segments each
    /// process maps go into `FILE.shm.csv`.
    #[arg(long, value_name = "FILE")]
    pub rss_log: Option<PathBuf>,
}

/// Resident memory over a run, per process (`--rss-log`).
///
/// Besides the resident set it samples the private part (`RssAnon` of
/// `/proc/<pid>/status`: the heap and stacks) and the shared part (`RssShmem`):
/// the Zenoh shared-memory pool the windowing service allocates windows from is
/// mapped by every process that receives them, each page counted in each one's
/// resident set from the first time it is touched — it steps up when a backlog
/// reaches further into the pool, bounded by the pool's size, and is no growth.
///
/// Which segments those are it records apart: each Zenoh shared-memory
/// segment (`/dev/shm/<id>.zenoh`) the first time a process is seen mapping
/// it, in `<FILE>.shm.csv` (`elapsed_s,process,segment,size_mb`), and the
/// report lists every segment with the processes that mapped it and when
/// (the one that made it is among the first; which processes map it, and
/// which do not, tell whose it is).
struct RssLog {
    file: std::fs::File,
    shm_file: std::fs::File,
    started: Instant,
    last: Option<Instant>,
    samples: Vec<RssSample>,
    /// (process, segment) pairs seen, with when and the segment's size.
    segments: BTreeMap<(String, String), (f64, f64)>,
}

struct RssSample {
    t: f64,
    name: String,
    rss_mb: f64,
    private_mb: f64,
}

/// Resident, private (anonymous) and shared-memory MB of `pid`.
fn proc_memory(pid: u32) -> Option<(f64, f64, f64)> {
    let st = procfs::process::Process::new(i32::try_from(pid).ok()?).ok()?.status().ok()?;
    let mb = |kb: Option<u64>| kb.map(|k| k as f64 / 1024.0);
    Some((mb(st.vmrss)?, mb(st.rssanon)?, mb(st.rssshmem)?))
}

/// The Zenoh shared-memory segments `pid` maps: (segment id, mapped MB).
fn zenoh_segments(pid: u32) -> Vec<(String, f64)> {
    let Some(maps) = i32::try_from(pid).ok().and_then(|p| procfs::process::Process::new(p).ok()).and_then(|p| p.maps().ok()) else {
        return Vec::new();
    };
    let mut out: BTreeMap<String, f64> = BTreeMap::new();
    for m in maps {
        if let procfs::process::MMapPath::Path(path) = &m.pathname {
            let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if path.starts_with("/dev/shm") && name.contains(".zenoh") {
                let id = name.split(".zenoh").next().unwrap_or_default().to_string();
                *out.entry(id).or_default() += (m.address.1 - m.address.0) as f64 / 1_048_576.0;
            }
        }
    }
    out.into_iter().collect()
}

/// Median of a non-empty slice.
fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
}

impl RssLog {
    const EVERY: Duration = Duration::from_secs(10);

    fn create(path: &Path) -> Result<RssLog> {
        let mut file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        writeln!(file, "elapsed_s,process,rss_mb,private_mb,shmem_mb,cpu_s")?;
        let shm_path = PathBuf::from(format!("{}.shm.csv", path.display()));
        let mut shm_file = std::fs::File::create(&shm_path).with_context(|| format!("creating {}", shm_path.display()))?;
        writeln!(shm_file, "elapsed_s,process,segment,size_mb")?;
        Ok(RssLog { file, shm_file, started: Instant::now(), last: None, samples: Vec::new(), segments: BTreeMap::new() })
    }

    /// Samples every process when the interval is up.
    fn tick(&mut self, procs: &[Proc]) -> Result<()> {
        if self.last.is_some_and(|l| l.elapsed() < Self::EVERY) {
            return Ok(());
        }
        self.last = Some(Instant::now());
        let t = self.started.elapsed().as_secs_f64();
        for pr in procs {
            let (Some((cpu_s, _)), Some((rss_mb, private_mb, shmem_mb))) = (crate::bench_pipeline::proc_stat(pr.pid()), proc_memory(pr.pid())) else {
                continue;
            };
            writeln!(self.file, "{t:.1},{},{rss_mb:.1},{private_mb:.1},{shmem_mb:.1},{cpu_s:.2}", pr.name)?;
            self.samples.push(RssSample { t, name: pr.name.clone(), rss_mb, private_mb });
            for (seg, mb) in zenoh_segments(pr.pid()) {
                if let std::collections::btree_map::Entry::Vacant(v) = self.segments.entry((pr.name.clone(), seg.clone())) {
                    v.insert((t, mb));
                    writeln!(self.shm_file, "{t:.1},{},{seg},{mb:.1}", pr.name)?;
                }
            }
        }
        self.file.flush()?;
        self.shm_file.flush()?;
        Ok(())
    }

    /// Per process, after the warm-up (the first sixth of the run, at least
    /// 60 s): the resident set at its end, its largest and smallest since and
    /// the growth of the largest over it; the same for private memory; and the
    /// trend — the median of the last fifth of the run against the median of
    /// the first fifth after the warm-up, which a swing (a conversion, an
    /// episode generated ahead) does not move and a leak does.
    fn report(&self) -> String {
        let end = self.samples.last().map_or(0.0, |s| s.t);
        let warm = (end / 6.0).max(60.0);
        let span = (end - warm) / 5.0;
        let mut names: Vec<&String> = self.samples.iter().map(|s| &s.name).collect();
        names.sort();
        names.dedup();
        let mut out = format!(
            "resident memory over {end:.0} s (warm-up: the first {warm:.0} s; trend: median of the last {span:.0} s vs the first {span:.0} s after warm-up):\n\
             | process | RSS after warm-up MB | max after MB | min after MB | growth % | private after warm-up MB | private max MB | private growth % | private trend % |\n\
             |---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
        );
        for n in names {
            let after: Vec<&RssSample> = self.samples.iter().filter(|s| &s.name == n && s.t >= warm).collect();
            let Some(first) = after.first() else { continue };
            let max = after.iter().map(|s| s.rss_mb).fold(f64::MIN, f64::max);
            let min = after.iter().map(|s| s.rss_mb).fold(f64::MAX, f64::min);
            let pmax = after.iter().map(|s| s.private_mb).fold(f64::MIN, f64::max);
            let early: Vec<f64> = after.iter().filter(|s| s.t < warm + span).map(|s| s.private_mb).collect();
            let late: Vec<f64> = after.iter().filter(|s| s.t >= end - span).map(|s| s.private_mb).collect();
            let trend = if early.is_empty() || late.is_empty() {
                "n/a".to_string()
            } else {
                let (e, l) = (median(&early), median(&late));
                format!("{:+.1}", (l - e) / e * 100.0)
            };
            out.push_str(&format!(
                "| {n} | {:.1} | {max:.1} | {min:.1} | {:+.1} | {:.1} | {pmax:.1} | {:+.1} | {trend} |\n",
                first.rss_mb,
                (max - first.rss_mb) / first.rss_mb * 100.0,
                first.private_mb,
                (pmax - first.private_mb) / first.private_mb * 100.0,
            ));
        }
        let mut by_segment: BTreeMap<&String, Vec<(f64, &String, f64)>> = BTreeMap::new();
        for ((name, seg), (t, mb)) in &self.segments {
            by_segment.entry(seg).or_default().push((*t, name, *mb));
        }
        let mut rows: Vec<(f64, String)> = by_segment
            .into_iter()
            .map(|(seg, mut seen)| {
                seen.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(b.1)));
                let who: Vec<String> = seen.iter().map(|(t, n, _)| format!("{n} {t:.0} s")).collect();
                (seen[0].0, format!("| {seg} | {:.1} | {} |\n", seen[0].2, who.join(", ")))
            })
            .collect();
        if !rows.is_empty() {
            rows.sort_by(|a, b| a.0.total_cmp(&b.0));
            out.push_str("\nZenoh shared-memory segments (first seen mapped, per process):\n| segment | MB | mapped by (first seen) |\n|---|---:|---|\n");
            for (_, r) in rows {
                out.push_str(&r);
            }
        }
        out
    }
}

/// A child process of the demo or the benchmark (`temu_runtime::supervise`).
pub(crate) type Proc = temu_runtime::supervise::Supervised;

/// Starts this `temu` binary with `args` as the child `name`, its log in `<logs>/<name>.log`
/// (`RUST_LOG` passed through, default `temu_runtime::telemetry::DEFAULT_LOG`).
pub(crate) fn spawn(name: &str, logs: &Path, args: &[String]) -> Result<Proc> {
    let exe = std::env::current_exe().context("finding the temu binary")?;
    let rust_log = std::env::var("RUST_LOG").unwrap_or_else(|_| temu_runtime::telemetry::DEFAULT_LOG.into());
    Proc::spawn(&exe, name, logs, args, None, &rust_log)
}

/// Opens `cfg`'s session, retrying until the router accepts it (a QUIC listener has no TCP port to probe).
async fn open_when_listening(cfg: &ZenohConfig, timeout: Duration) -> Result<zenoh::Session> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        match cfg.open().await {
            Ok(s) => return Ok(s),
            Err(e) if tokio::time::Instant::now() >= deadline => return Err(e.context("the router never accepted the demo's session")),
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

pub fn run(args: DemoArgs) -> Result<()> {
    if !args.model.is_file() {
        bail!("model {} not found (run from the repository root, or pass --model)", args.model.display());
    }
    if !(args.duration > 0.0) || !(args.rate > 0.0) || args.robots == 0 {
        bail!("--duration, --rate and --robots must be positive");
    }
    let out = args.out.clone().unwrap_or_else(|| {
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        PathBuf::from(format!("out/demo-{t}"))
    });
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    // The window spec the model was trained on.
    temu_infer::ortlib::init(None)?;
    let model = temu_infer::model::Model::load(&args.model, 1)?;
    let spec_path = out.join("spec.json");
    std::fs::write(&spec_path, model.info.spec.to_json())?;
    println!("model {} (spec {}), output in {}", model.info.id, model.info.spec_id, out.display());
    drop(model);
    let onset_spec = if args.no_onset {
        None
    } else {
        if !args.onset_model.is_file() {
            bail!("slip-onset model {} not found (pass --onset-model, or --no-onset)", args.onset_model.display());
        }
        let m = temu_infer::model::Model::load(&args.onset_model, 1)?;
        if m.info.task != temu_schemas::keys::Task::Onset {
            bail!("{} is a {} model, not a slip-onset one", args.onset_model.display(), m.info.task);
        }
        let path = out.join("onset-spec.json");
        std::fs::write(&path, m.info.spec.to_json())?;
        println!("slip-onset model {} (spec {})", m.info.id, m.info.spec_id);
        Some(path)
    };

    let addr = RouterAddr::for_run(args.transport, args.secure, &out)?;
    let fleet = out.join("fleet");
    let endpoint = addr.endpoint();
    if args.secure {
        let robots = (0..args.robots).map(crate::sim_cmd::robot_id).collect();
        temu_runtime::certs::make_fleet(&temu_runtime::certs::CertsRequest {
            dir: fleet.clone(),
            ingest: vec![("demo".into(), robots)],
            days: 2,
            ..Default::default()
        })?;
        println!("secure profile: fleet CA and identities in {}, mTLS (QUIC) and the fleet's access control", fleet.display());
    }
    let identity = |cn: &str| temu_runtime::TlsFiles {
        ca: fleet.join("ca.pem"),
        cert: fleet.join(cn).join("cert.pem"),
        key: fleet.join(cn).join("key.pem"),
    };
    // The Zenoh flags of a process joining as `role` (its identity in the secure profile).
    let client = |role: &str, mut v: Vec<String>| {
        v.extend(["--mode".into(), "client".into(), "--connect".into(), endpoint.clone(), "--no-multicast".into()]);
        if args.secure {
            let t = identity(role);
            for (flag, path) in [("--tls-ca", &t.ca), ("--tls-cert", &t.cert), ("--tls-key", &t.key)] {
                v.extend([flag.to_string(), path.display().to_string()]);
            }
        }
        v
    };
    let observer = ZenohConfig { tls: args.secure.then(|| identity("temu-operator")), ..addr.client() };
    let s = |x: &str| x.to_string();
    let p = |x: &Path| x.display().to_string();
    let mut procs: Vec<Proc> = Vec::new();
    let result = (|| -> Result<()> {
        let mut router = vec![s("router"), s("--listen"), endpoint.clone(), s("--no-multicast")];
        if args.secure {
            router.extend([s("--zenoh-config"), p(&fleet.join("router.json5"))]);
        }
        procs.push(spawn("router", &logs, &router)?);
        if !args.secure {
            addr.wait_listening(Duration::from_secs(10))?;
        }
        // Every service's figures at shutdown, read back for the closing lines.
        let summary_of = |name: &str| [s("--summary"), p(&logs.join(format!("{name}.summary.json")))];
        let with = |mut v: Vec<String>, name: &str| {
            v.extend(summary_of(name));
            v
        };
        procs.push(spawn("window", &logs, &client("temu-window", with(vec![s("window"), s("--spec"), p(&spec_path), s("--instance"), s("demo")], "window")))?);
        if let Some(spec) = &onset_spec {
            let args = vec![s("window"), s("--spec"), p(spec), s("--task"), s("onset"), s("--instance"), s("demo-onset")];
            procs.push(spawn("window-onset", &logs, &client("temu-window", with(args, "window-onset")))?);
        }
        let mut metrics = vec![s("metrics"), s("--summary"), p(&out.join("summary.json")), s("--episodes"), p(&out.join("episodes.jsonl")), s("--prometheus"), s("127.0.0.1:0"), s("--instance"), s("demo")];
        match &args.rerun_connect {
            _ if args.no_rerun => metrics.push(s("--no-rerun")),
            Some(url) => metrics.extend([s("--rerun-connect"), url.clone()]),
            None => metrics.extend([s("--rrd"), p(&out.join("metrics.rrd"))]),
        }
        procs.push(spawn("metrics", &logs, &client("temu-metrics", metrics))?);
        if !args.no_record {
            procs.push(spawn("record", &logs, &client("temu-recorder", with(vec![s("record"), s("--out"), p(&out.join("archive")), s("--instance"), s("demo")], "record")))?);
        }
        procs.push(spawn("infer", &logs, &client("temu-infer", with(vec![s("infer"), s("--model"), p(&args.model), s("--instance"), s("demo")], "infer")))?);
        if onset_spec.is_some() {
            let a = vec![s("infer"), s("--model"), p(&args.onset_model), s("--instance"), s("demo-onset")];
            procs.push(spawn("infer-onset", &logs, &client("temu-infer", with(a, "infer-onset")))?);
        }
        let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
        rt.block_on(async {
            let session = open_when_listening(&observer, Duration::from_secs(20)).await?;
            let mut wanted = vec!["window", "infer", "metrics"];
            if !args.no_record {
                wanted.push("recorder");
            }
            if onset_spec.is_some() {
                wanted.extend(["window", "infer"]);
            }
            wait_services(&session, &wanted, &mut procs, &logs, Duration::from_secs(60)).await?;
            let alerts = session
                .declare_subscriber(keys::topic_selector(None, Topic::SlipAlert))
                .with(zenoh::handlers::FifoChannel::new(4096))
                .await
                .map_err(zerr)?;
            let slipping = session
                .declare_subscriber(keys::topic_selector(None, Topic::SlippingAlert))
                .with(zenoh::handlers::FifoChannel::new(4096))
                .await
                .map_err(zerr)?;
            let source = if let Some(archive) = &args.replay {
                println!("services up; replaying {} (rate ×{}, at most {} s) — slip and slipping alerts:", archive.display(), args.rate, args.duration);
                let mut v = vec![s("replay"), p(archive), s("--rate"), args.rate.to_string(), s("--instance"), s("demo")];
                v.extend(args.qos.map(|q| [s("--qos"), s(q.name())]).into_iter().flatten());
                v
            } else {
                println!("services up; simulating {} robots for {} s (rate ×{}) — slip and slipping alerts:", args.robots, args.duration, args.rate);
                Vec::new()
            };
            let mut ingest = vec![
                s("ingest"),
                s("--robots"),
                args.robots.to_string(),
                s("--seed"),
                args.seed.to_string(),
                s("--episodes"),
                s("100000"),
                s("--rate"),
                args.rate.to_string(),
                s("--instance"),
                s("demo"),
            ];
            if let Some(q) = args.jpeg_quality {
                ingest.extend([s("--jpeg-quality"), q.to_string()]);
            }
            ingest.extend(args.qos.map(|q| [s("--qos"), s(q.name())]).into_iter().flatten());
            ingest.extend(summary_of("ingest"));
            let replaying = !source.is_empty();
            if replaying {
                procs.push(spawn("replay", &logs, &client("temu-ingest-demo", source))?);
            } else {
                procs.push(spawn("ingest", &logs, &client("temu-ingest-demo", ingest))?);
            }
            let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(args.duration);
            let (mut n, mut n_slipping) = (0u64, 0u64);
            let mut rss = args.rss_log.as_deref().map(RssLog::create).transpose()?;
            let print_slipping = |bytes: &[u8], key: &str| match temu_schemas::inference::SlippingAlert::from_json(bytes) {
                Ok(a) => println!("{}", temu_infer::cli::format_slipping(&a)),
                Err(e) => println!("unreadable slipping alert on {key}: {e}"),
            };
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(deadline) => break,
                    _ = tokio::signal::ctrl_c() => { println!("interrupted"); break }
                    s = alerts.recv_async() => {
                        let Ok(sample) = s else { break };
                        n += 1;
                        match SlipAlert::from_json(&sample.payload().to_bytes()) {
                            Ok(a) => println!("{}", temu_infer::cli::format_alert(&a)),
                            Err(e) => println!("unreadable alert on {}: {e}", sample.key_expr()),
                        }
                        let _ = std::io::stdout().flush();
                    }
                    s = slipping.recv_async() => {
                        let Ok(sample) = s else { break };
                        n_slipping += 1;
                        print_slipping(&sample.payload().to_bytes(), sample.key_expr().as_str());
                        let _ = std::io::stdout().flush();
                    }
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {
                        if let Some(r) = rss.as_mut() {
                            r.tick(&procs)?;
                        }
                        // A replay ends by itself once it has published the archive.
                        if replaying && procs.last_mut().expect("the source is last").exited()?.is_some() {
                            break;
                        }
                        for pr in procs.iter_mut() {
                            pr.check_alive()?;
                        }
                    }
                }
            }
            // Stop the source, let the last windows (lateness) and predictions through.
            let mut ingest = procs.pop().expect("ingest is last");
            ingest.interrupt();
            ingest.wait(Duration::from_secs(20))?;
            let drain = tokio::time::Instant::now() + Duration::from_secs(2);
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(drain) => break,
                    s = alerts.recv_async() => {
                        let Ok(sample) = s else { break };
                        n += 1;
                        if let Ok(a) = SlipAlert::from_json(&sample.payload().to_bytes()) {
                            println!("{}", temu_infer::cli::format_alert(&a));
                        }
                    }
                    s = slipping.recv_async() => {
                        let Ok(sample) = s else { break };
                        n_slipping += 1;
                        print_slipping(&sample.payload().to_bytes(), sample.key_expr().as_str());
                    }
                }
            }
            println!("{n} slip alerts, {n_slipping} slipping alerts");
            if let Some(r) = rss.as_mut() {
                r.last = None;
                r.tick(&procs)?;
                println!("\n{}(every sample: {})", r.report(), args.rss_log.as_deref().map(|p| p.display().to_string()).unwrap_or_default());
            }
            drop(alerts);
            drop(slipping);
            session.close().await.map_err(zerr)?;
            anyhow::Ok(())
        })
    })();
    // Stop the services in pipeline order, whatever happened: the source (if
    // it is still running), the windowing services, inference, then the
    // recorder and the metrics service, the router last — so that a window
    // emitted while its windowing service stops still finds its inference
    // service, and every prediction reaches the metrics service.
    let mut stop_err = None;
    procs.sort_by_key(|pr| stop_rank(&pr.name));
    for mut pr in procs {
        pr.interrupt();
        let grace = if pr.name == "router" { 10 } else { 30 };
        if let Err(e) = pr.wait(Duration::from_secs(grace)) {
            if pr.name != "router" {
                stop_err.get_or_insert(e);
            }
        }
    }
    result?;
    if let Some(e) = stop_err {
        return Err(e);
    }
    let summary_path = out.join("summary.json");
    let text = std::fs::read_to_string(&summary_path).with_context(|| format!("reading {}", summary_path.display()))?;
    let summary: temu_metrics::core::Summary = serde_json::from_str(&text)?;
    println!("\n{}", temu_metrics::format_summary(&summary));
    println!("{}", pipeline_line(&logs, args.replay.is_none(), !args.no_record)?);
    if onset_spec.is_some() {
        println!("{}", onset_pipeline_line(&logs)?);
    }
    println!(
        "Rerun recording: {}",
        if args.no_rerun {
            "none (--no-rerun)".to_string()
        } else if args.rerun_connect.is_some() {
            "streamed live".to_string()
        } else {
            out.join("metrics.rrd").display().to_string()
        }
    );
    if !args.no_record {
        println!("archive: {} (temu archive info {0})", out.join("archive").display());
    }
    println!("logs: {}", logs.display());
    Ok(())
}

/// Where a process of the demo comes in the stopping order (see `run`):
/// upstream first, the router last.
fn stop_rank(name: &str) -> u8 {
    match name {
        "window" | "window-onset" => 1,
        "infer" | "infer-onset" => 2,
        "record" | "metrics" => 3,
        "router" => 4,
        _ => 0, // the source: ingest or replay
    }
}

/// What the services said of themselves at shutdown (their `--summary`
/// files; a missing file or figure is an error).
fn pipeline_line(logs: &Path, simulated: bool, recorded: bool) -> Result<String> {
    use temu_runtime::report::read_summary;
    let w: temu_windower::WindowerSummary = read_summary(&logs.join("window.summary.json"))?;
    let i: temu_infer::InferSummary = read_summary(&logs.join("infer.summary.json"))?;
    let mut line = String::from("pipeline:");
    if simulated {
        let g: temu_ingest::IngestSummary = read_summary(&logs.join("ingest.summary.json"))?;
        line += &format!(" ingest published {} messages ({} failed);", g.messages, g.publish_errors);
    }
    line += &window_infer_part(&w, &i);
    if recorded {
        let r: temu_recorder::RecordSummary = read_summary(&logs.join("record.summary.json"))?;
        line += &format!("; recorder {} messages ({} malformed, {} unwritten)", r.messages, r.malformed, r.unwritten);
    }
    Ok(line)
}

/// The windowing → inference part of a pipeline line: what went in, came out, was dropped, and the Zenoh
/// transports each service's session lost under it (what was in flight on one is lost).
fn window_infer_part(w: &temu_windower::WindowerSummary, i: &temu_infer::InferSummary) -> String {
    format!(
        " window {} samples → {} windows ({} refused, {} lost to full lanes, {} clock resets, {} transports closed); \
         infer {} windows → {} predictions, {} alerts ({} windows dropped by the queue, {} refused, {} transports closed)",
        w.samples,
        w.windows,
        w.dropped,
        w.input_dropped.values().sum::<u64>(),
        w.clock_resets,
        w.transports_closed,
        i.windows,
        i.predictions,
        i.alerts,
        i.queue_dropped,
        i.refused,
        i.transports_closed
    )
}

/// The slip-onset model's own windowing and inference services, from their summaries.
fn onset_pipeline_line(logs: &Path) -> Result<String> {
    use temu_runtime::report::read_summary;
    let w: temu_windower::WindowerSummary = read_summary(&logs.join("window-onset.summary.json"))?;
    let i: temu_infer::InferSummary = read_summary(&logs.join("infer-onset.summary.json"))?;
    Ok(format!("slip-onset pipeline:{}", window_infer_part(&w, &i)))
}

/// How the processes of a demo or benchmark reach their router on this machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// A Unix-domain socket (Zenoh `unixsock-stream`) in the run's folder: how services on the router's own
    /// host should connect.
    Unix,
    /// Loopback TCP: what a service on another host uses, without the network in between. Loopback's MTU is
    /// 64 KiB, so a busy link whose receive window has shrunk under one segment can send nothing for seconds
    /// (BENCHMARKS.md, "Why Zenoh closed a transport at 32 robots").
    Tcp,
}

impl Transport {
    /// In words, for reports.
    pub fn describe(self) -> &'static str {
        match self {
            Transport::Unix => "a Unix-domain socket",
            Transport::Tcp => "loopback TCP",
        }
    }
}

/// Where the router of a demo or benchmark run (or the listening peer of a peer-to-peer measurement) listens: a
/// loopback TCP port, a Unix socket, or (the secure profile) a loopback UDP port for mTLS over QUIC.
#[derive(Clone, Debug)]
pub(crate) enum RouterAddr {
    Tcp(u16),
    Unix(PathBuf),
    Quic(u16),
}

impl RouterAddr {
    /// A run's router: over `transport`, or over QUIC for the secure profile (mTLS needs it) whatever
    /// `transport` says.
    pub(crate) fn for_run(transport: Transport, secure: bool, dir: &Path) -> Result<RouterAddr> {
        if secure {
            Ok(RouterAddr::Quic(free_port()?))
        } else {
            RouterAddr::new(transport, dir)
        }
    }

    /// A free address of `transport`: a free port, or `router-N.sock` in `dir` (N counts this process's
    /// sockets; in the temporary folder where that path is longer than a socket address holds).
    pub(crate) fn new(transport: Transport, dir: &Path) -> Result<RouterAddr> {
        Ok(match transport {
            Transport::Tcp => RouterAddr::Tcp(free_port()?),
            Transport::Unix => {
                static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
                let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
                let mut path = std::path::absolute(dir.join(format!("router-{n}.sock")))?;
                // sun_path holds 108 bytes on Linux, 104 elsewhere, with its terminating NUL.
                if path.as_os_str().len() >= 100 {
                    path = std::env::temp_dir().join(format!("temu-{}-{n}.sock", std::process::id()));
                }
                match std::fs::remove_file(&path) {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => return Err(e).with_context(|| format!("removing the stale socket {}", path.display())),
                }
                RouterAddr::Unix(path)
            }
        })
    }

    /// The Zenoh endpoint: `tcp/127.0.0.1:PORT`, `unixsock-stream//PATH` or `quic/127.0.0.1:PORT`.
    pub(crate) fn endpoint(&self) -> String {
        match self {
            RouterAddr::Tcp(port) => format!("tcp/127.0.0.1:{port}"),
            RouterAddr::Unix(path) => format!("unixsock-stream/{}", path.display()),
            RouterAddr::Quic(port) => format!("quic/127.0.0.1:{port}"),
        }
    }

    /// A client session of this router (multicast scouting off).
    pub(crate) fn client(&self) -> ZenohConfig {
        ZenohConfig {
            mode: Some(Mode::Client),
            connect: Some(vec![self.endpoint()]),
            listen: Some(vec![]),
            multicast_scouting: Some(false),
            ..ZenohConfig::default()
        }
    }

    /// An in-process router listening here.
    pub(crate) fn router(&self) -> ZenohConfig {
        ZenohConfig { mode: Some(Mode::Router), listen: Some(vec![self.endpoint()]), connect: Some(vec![]), ..self.client() }
    }

    /// A peer session listening here (the receiving end of a peer-to-peer measurement).
    pub(crate) fn peer_listening(&self) -> ZenohConfig {
        ZenohConfig { mode: Some(Mode::Peer), ..self.router() }
    }

    /// A peer session connecting to the one listening here.
    pub(crate) fn peer_connecting(&self) -> ZenohConfig {
        ZenohConfig { mode: Some(Mode::Peer), ..self.client() }
    }

    /// Waits until a router accepts connections here (a QUIC listener has no stream to probe: open its sessions
    /// with retries instead).
    pub(crate) fn wait_listening(&self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            let up = match self {
                RouterAddr::Tcp(port) => std::net::TcpStream::connect(("127.0.0.1", *port)).is_ok(),
                RouterAddr::Unix(path) => std::os::unix::net::UnixStream::connect(path).is_ok(),
                RouterAddr::Quic(_) => bail!("{}: a QUIC listener cannot be probed", self.endpoint()),
            };
            if up {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Err(anyhow!("the router did not listen on {} within {timeout:?}", self.endpoint()))
    }
}

pub(crate) async fn wait_services(session: &zenoh::Session, wanted: &[&str], procs: &mut [Proc], logs: &Path, timeout: Duration) -> Result<()> {
    let deadline = Instant::now() + timeout;
    let sel = keys::liveliness_selector(None).map_err(|e| anyhow!("{e}"))?;
    loop {
        let replies = session.liveliness().get(sel.clone()).timeout(Duration::from_secs(1)).await.map_err(zerr)?;
        let mut up = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(sample) = r.result() {
                if let Ok((svc, _)) = keys::parse_liveliness(sample.key_expr().as_str()) {
                    up.push(svc);
                }
            }
        }
        // A name wanted twice (two windowing services, one per model) needs two tokens.
        if wanted.iter().all(|w| up.iter().filter(|u| u == w).count() >= wanted.iter().filter(|x| *x == w).count()) {
            return Ok(());
        }
        for pr in procs.iter_mut() {
            pr.check_alive()?;
        }
        if Instant::now() > deadline {
            bail!("services not up within {timeout:?}: up {up:?}, wanted {wanted:?}; see {}", logs.display());
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}
