//! What a running service tells about itself: its summary (the figures it
//! prints at shutdown) kept current while it runs, and shown three ways —
//!
//! - **Prometheus** on `--prometheus ADDR` (`GET /metrics`): the summary
//!   encoded by the `prometheus-client` crate (OpenMetrics text, which
//!   Prometheus scrapes natively) as counters, gauges and histograms named
//!   `temu_<service>_<what>[_<unit>]_total`, `robot` (or `stream`, `reason`)
//!   as labels; served by hyper with at most [`MAX_CONNECTIONS`] open
//!   connections and a [`HEADER_TIMEOUT`] to send the request. `GET /summary`
//!   answers the summary as JSON. Anything else is 404 (405 for a method
//!   other than GET).
//! - **A Zenoh queryable** `temu/v1/@control/<service>/<instance>/summary`
//!   answering the summary as JSON (operator-only under the secure
//!   profile's access control, like every control key).
//! - **A file** at shutdown (`--summary FILE`, JSON, written to a temporary
//!   name and renamed), which `temu bench` and `temu demo` read: a figure
//!   missing from it is an error there, never a 0.
//!
//! The summary's JSON layout is the service's summary type, serialised by
//! serde; the field docs of `WindowerSummary`, `InferSummary`,
//! `RecordSummary`, `IngestSummary` and the metrics `Summary` are its schema,
//! and `schemas/json/summary/<service>.schema.json` states it for readers in
//! other languages (a test checks real summaries against those files).
//!
//! A service's loop owns its summary and calls [`Report::set`] on a timer
//! ([`REFRESH`]) and once more at the end; a scrape or a query reads the
//! latest copy and never blocks that loop for longer than a clone.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::fmt::Debug;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use http_body_util::Full;
use hyper::body::Bytes;
use hyper::{Method, Request, Response, StatusCode};
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;
pub use prometheus_client::registry::Unit;
use serde::Serialize;
use temu_schemas::keys;

use crate::{zerr, ServiceContext};

/// How often a service refreshes its published summary.
pub const REFRESH: Duration = Duration::from_millis(500);

/// Open scrape connections at most; more wait in the kernel's backlog.
pub const MAX_CONNECTIONS: usize = 16;

/// Time a client has to send its request head.
pub const HEADER_TIMEOUT: Duration = Duration::from_secs(5);

/// The OpenMetrics content type `prometheus-client` writes.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// A summary a service can show: serialisable, and encodable as metrics.
pub trait Exposition: Serialize + Clone + Debug + Send + Sync + 'static {
    /// Writes the summary's figures as metrics (names without the
    /// `temu_<service>_` prefix, which the registry adds).
    fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result;
}

/// The latest copy of a service's summary.
#[derive(Debug)]
pub struct Report<S> {
    latest: Arc<Mutex<S>>,
}

impl<S> Clone for Report<S> {
    fn clone(&self) -> Self {
        Report { latest: self.latest.clone() }
    }
}

impl<S: Exposition> Report<S> {
    pub fn new(initial: S) -> Report<S> {
        Report { latest: Arc::new(Mutex::new(initial)) }
    }

    /// Replaces the published copy.
    pub fn set(&self, s: &S) {
        *self.latest.lock().unwrap_or_else(|p| p.into_inner()) = s.clone();
    }

    /// Changes the published copy in place (services whose counts are
    /// shared between threads keep them here and need no refresh).
    pub fn update<R>(&self, f: impl FnOnce(&mut S) -> R) -> R {
        f(&mut self.latest.lock().unwrap_or_else(|p| p.into_inner()))
    }

    pub fn get(&self) -> S {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The OpenMetrics text of the latest copy, names prefixed `temu_<service>_`.
    pub fn render(&self, service: &str) -> String {
        let mut registry = Registry::with_prefix(format!("temu_{service}"));
        registry.register_collector(Box::new(Collect(self.clone())));
        let mut out = String::new();
        // Writing into a String cannot fail; an encoder error would be a bug in a collector.
        if let Err(e) = prometheus_client::encoding::text::encode(&mut out, &registry) {
            tracing::error!("encoding the metrics failed: {e}");
        }
        out
    }

    /// Starts showing the summary: the control queryable, and the HTTP
    /// endpoint when `prometheus` is `Some(host:port)` (port 0 picks one).
    pub async fn expose(&self, ctx: &ServiceContext, prometheus: Option<&str>) -> Result<Exposed> {
        let key = keys::control_key(&ctx.service, &ctx.instance, "summary").context("summary control key")?;
        let q = ctx.session.declare_queryable(key.clone()).await.map_err(zerr).with_context(|| format!("declaring {key}"))?;
        let report = self.clone();
        let query = tokio::spawn(async move {
            while let Ok(query) = q.recv_async().await {
                let json = match serde_json::to_vec(&report.get()) {
                    Ok(j) => j,
                    Err(e) => {
                        tracing::error!("summary not serialisable: {e}");
                        continue;
                    }
                };
                let key = query.key_expr().clone();
                if let Err(e) = query.reply(key, json).encoding(zenoh::bytes::Encoding::APPLICATION_JSON).await {
                    tracing::warn!("summary reply failed: {e}");
                }
            }
        });
        let http = match prometheus {
            Some(addr) => {
                let (bound, task) = serve(addr, self.clone(), ctx.service.clone()).await?;
                tracing::info!(%bound, "Prometheus metrics on http://{bound}/metrics");
                Some((bound, task))
            }
            None => None,
        };
        Ok(Exposed { query, http })
    }
}

impl<S: Exposition> Report<S> {
    /// The end of a run: `last` published (for a scrape that comes before the
    /// process exits), the endpoints stopped, and `last` written to `path`
    /// (`--summary`) when one is set.
    pub fn finish(&self, exposed: Exposed, last: &S, path: Option<&Path>) -> Result<()> {
        self.set(last);
        exposed.stop();
        match path {
            Some(p) => write_summary(p, last),
            None => Ok(()),
        }
    }
}

/// The running endpoints; dropping it (or [`Exposed::stop`]) ends them.
pub struct Exposed {
    query: tokio::task::JoinHandle<()>,
    http: Option<(std::net::SocketAddr, tokio::task::JoinHandle<()>)>,
}

impl Exposed {
    /// Where `/metrics` is served, when it is.
    pub fn prometheus_addr(&self) -> Option<std::net::SocketAddr> {
        self.http.as_ref().map(|(a, _)| *a)
    }

    pub fn stop(&self) {
        self.query.abort();
        if let Some((_, t)) = &self.http {
            t.abort();
        }
    }
}

impl Drop for Exposed {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Writes `summary` as pretty JSON to `path` (a temporary file renamed over
/// it, so a reader never sees half a summary).
pub fn write_summary<S: Serialize>(path: &Path, summary: &S) -> Result<()> {
    let json = serde_json::to_vec_pretty(summary).context("serialising the summary")?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, &json).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// A service's `--summary` file, as written by [`write_summary`] (a missing
/// file, or one that lacks a figure of `T`, is an error: never a 0).
pub fn read_summary<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading the service summary {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a complete service summary", path.display()))
}

#[derive(Debug)]
struct Collect<S>(Report<S>);

impl<S: Exposition> prometheus_client::collector::Collector for Collect<S> {
    fn encode(&self, mut encoder: DescriptorEncoder<'_>) -> std::fmt::Result {
        let s = self.0.get();
        s.expose(&mut Metrics { enc: &mut encoder })
    }
}

/// Labels of one series: `(name, value)` pairs.
pub type Labels = Vec<(&'static str, String)>;

/// Cumulative bucket counts of one histogram series, for
/// [`Metrics::histograms`]: `(upper bound, observations ≤ bound)`, ascending,
/// plus the sum and count of every observation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Buckets {
    pub le: Vec<(f64, u64)>,
    pub sum: f64,
    pub count: u64,
}

/// Writes metric families for a collector (see [`Exposition`]).
pub struct Metrics<'a, 'b> {
    enc: &'a mut DescriptorEncoder<'b>,
}

impl Metrics<'_, '_> {
    /// A counter `<name>_total`.
    pub fn counter(&mut self, name: &str, help: &str, v: u64) -> std::fmt::Result {
        let c = ConstCounter::new(v);
        let m = self.enc.encode_descriptor(name, help, None, c.metric_type())?;
        c.encode(m)
    }

    /// A counter family, one series per label set (none: the family is left out).
    pub fn counters(&mut self, name: &str, help: &str, series: impl IntoIterator<Item = (Labels, u64)>) -> std::fmt::Result {
        let series: Vec<(Labels, u64)> = series.into_iter().collect();
        if series.is_empty() {
            return Ok(());
        }
        let mut m = self.enc.encode_descriptor(name, help, None, MetricType::Counter)?;
        for (labels, v) in &series {
            ConstCounter::new(*v).encode(m.encode_family(labels)?)?;
        }
        Ok(())
    }

    /// An info metric `<name>_info` with `labels` and value 1.
    pub fn info(&mut self, name: &str, help: &str, labels: Labels) -> std::fmt::Result {
        let mut m = self.enc.encode_descriptor(name, help, None, MetricType::Info)?;
        m.encode_info(&labels)
    }

    /// A gauge.
    pub fn gauge(&mut self, name: &str, help: &str, unit: Option<Unit>, v: f64) -> std::fmt::Result {
        let g = ConstGauge::new(v);
        let m = self.enc.encode_descriptor(name, help, unit.as_ref(), g.metric_type())?;
        g.encode(m)
    }

    /// A gauge family, one series per label set (none: left out).
    pub fn gauges(&mut self, name: &str, help: &str, unit: Option<Unit>, series: impl IntoIterator<Item = (Labels, f64)>) -> std::fmt::Result {
        let series: Vec<(Labels, f64)> = series.into_iter().collect();
        if series.is_empty() {
            return Ok(());
        }
        let mut m = self.enc.encode_descriptor(name, help, unit.as_ref(), MetricType::Gauge)?;
        for (labels, v) in &series {
            ConstGauge::new(*v).encode(m.encode_family(labels)?)?;
        }
        Ok(())
    }

    /// A histogram family (cumulative buckets, `+Inf` added), one series per label set.
    pub fn histograms(&mut self, name: &str, help: &str, unit: Option<Unit>, series: impl IntoIterator<Item = (Labels, Buckets)>) -> std::fmt::Result {
        let series: Vec<(Labels, Buckets)> = series.into_iter().collect();
        if series.is_empty() {
            return Ok(());
        }
        let mut m = self.enc.encode_descriptor(name, help, unit.as_ref(), MetricType::Histogram)?;
        for (labels, b) in &series {
            // The encoder takes per-bucket counts and accumulates them; `f64::MAX` is `+Inf`.
            let mut per = Vec::with_capacity(b.le.len() + 1);
            let mut below = 0;
            for &(le, cum) in &b.le {
                per.push((le, cum.saturating_sub(below)));
                below = cum.max(below);
            }
            per.push((f64::MAX, b.count.saturating_sub(below)));
            m.encode_family(labels)?.encode_histogram::<prometheus_client::encoding::NoLabelSet>(b.sum, b.count, &per, None)?;
        }
        Ok(())
    }
}

/// `robot` → value maps as labelled series.
pub fn by<'a, V: Copy + 'a>(label: &'static str, map: impl IntoIterator<Item = (&'a String, &'a V)>) -> Vec<(Labels, V)> {
    map.into_iter().map(|(k, v)| (vec![(label, k.clone())], *v)).collect()
}

/// Per-key counts (keys `temu/v1/<robot>/sensor/<stream>` and the like) as
/// series labelled `robot` and `topic` (`keys::parse`; a key that is not a
/// TEMU key keeps its whole text as the topic).
pub fn by_robot_and_topic(map: &BTreeMap<String, u64>) -> Vec<(Labels, u64)> {
    map.iter()
        .map(|(key, v)| {
            let (robot, topic) = match keys::parse(key) {
                Ok((robot, topic)) => (robot.as_str().to_string(), topic.to_string()),
                Err(_) => (String::new(), key.clone()),
            };
            (vec![("robot", robot), ("topic", topic)], *v)
        })
        .collect()
}

type Body = Full<Bytes>;

fn reply(status: StatusCode, content_type: &str, body: impl Into<Bytes>) -> Response<Body> {
    let mut r = Response::new(Full::new(body.into()));
    *r.status_mut() = status;
    if let Ok(v) = hyper::header::HeaderValue::from_str(content_type) {
        r.headers_mut().insert(hyper::header::CONTENT_TYPE, v);
    }
    r
}

fn route<S: Exposition>(req: &Request<hyper::body::Incoming>, report: &Report<S>, service: &str) -> Response<Body> {
    if req.method() != Method::GET && req.method() != Method::HEAD {
        return reply(StatusCode::METHOD_NOT_ALLOWED, "text/plain", "only GET\n");
    }
    match req.uri().path() {
        "/metrics" => reply(StatusCode::OK, CONTENT_TYPE, report.render(service)),
        "/summary" => match serde_json::to_vec_pretty(&report.get()) {
            Ok(j) => reply(StatusCode::OK, "application/json", j),
            Err(e) => reply(StatusCode::INTERNAL_SERVER_ERROR, "text/plain", format!("{e}\n")),
        },
        _ => reply(StatusCode::NOT_FOUND, "text/plain", "GET /metrics or /summary\n"),
    }
}

/// Serves `/metrics` and `/summary` until the task is aborted; returns the
/// bound address.
pub async fn serve<S: Exposition>(listen: &str, report: Report<S>, service: String) -> Result<(std::net::SocketAddr, tokio::task::JoinHandle<()>)> {
    let listener = tokio::net::TcpListener::bind(listen).await.with_context(|| format!("binding the Prometheus endpoint {listen}"))?;
    let addr = listener.local_addr()?;
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    let task = tokio::spawn(async move {
        let service: Arc<str> = service.into();
        loop {
            // A free slot first, then the connection: at most MAX_CONNECTIONS are served at once.
            let Ok(permit) = slots.clone().acquire_owned().await else { return };
            let sock = match listener.accept().await {
                Ok((sock, _)) => sock,
                Err(e) => {
                    // E.g. out of file descriptors: wait instead of spinning on the error.
                    tracing::warn!("Prometheus endpoint: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    continue;
                }
            };
            let (report, service) = (report.clone(), service.clone());
            tokio::spawn(async move {
                let svc = hyper::service::service_fn(move |req| {
                    let r = route(&req, &report, &service);
                    async move { Ok::<_, Infallible>(r) }
                });
                let conn = hyper::server::conn::http1::Builder::new()
                    .timer(hyper_util::rt::TokioTimer::new())
                    .header_read_timeout(HEADER_TIMEOUT)
                    .keep_alive(true)
                    .serve_connection(hyper_util::rt::TokioIo::new(sock), svc);
                if let Err(e) = conn.await {
                    tracing::debug!("Prometheus endpoint connection: {e}");
                }
                drop(permit);
            });
        }
    });
    Ok((addr, task))
}

/// Asks every instance of `service` for its summary (operator tools, tests).
pub async fn query_summaries(session: &zenoh::Session, service: &str, timeout: Duration) -> Result<Vec<(String, serde_json::Value)>> {
    let sel = keys::control_selector(service, "summary").context("summary selector")?;
    let replies = session.get(sel).timeout(timeout).await.map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => {
                let v: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes())
                    .with_context(|| format!("summary from {}", sample.key_expr()))?;
                out.push((sample.key_expr().as_str().to_string(), v));
            }
            Err(e) => tracing::warn!("summary query error reply: {:?}", e.payload().to_bytes()),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[derive(Debug, Clone, Default, Serialize)]
    struct Figures {
        things: u64,
        per_robot: BTreeMap<String, u64>,
        #[serde(skip)]
        latency: Buckets,
    }

    impl Exposition for Figures {
        fn expose(&self, m: &mut Metrics<'_, '_>) -> std::fmt::Result {
            m.counter("things", "Things counted.", self.things)?;
            m.counters("lost", "Lost, per robot.", by("robot", &self.per_robot))?;
            m.histograms("latency", "Latency.", Some(Unit::Seconds), [(vec![("stage", "x".to_string())], self.latency.clone())])
        }
    }

    async fn get(addr: std::net::SocketAddr, path: &str) -> String {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").as_bytes()).await.unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).await.unwrap();
        out
    }

    #[test]
    fn per_key_counts_are_labelled_by_robot_and_topic() {
        let m = BTreeMap::from([("temu/v1/r3/sensor/tactile".to_string(), 4), ("other/key".to_string(), 1)]);
        let s = by_robot_and_topic(&m);
        assert!(s.contains(&(vec![("robot", "r3".into()), ("topic", "sensor/tactile".into())], 4)), "{s:?}");
        assert!(s.contains(&(vec![("robot", String::new()), ("topic", "other/key".into())], 1)), "{s:?}");
    }

    #[tokio::test]
    async fn metrics_are_openmetrics_text_and_the_server_is_bounded() {
        let report = Report::new(Figures::default());
        report.update(|f| {
            f.things = 7;
            f.per_robot.insert("r1".into(), 2);
            f.latency = Buckets { le: vec![(0.001, 1), (0.01, 3)], sum: 0.02, count: 4 };
        });
        let (addr, task) = serve("127.0.0.1:0", report.clone(), "svc".into()).await.unwrap();
        let text = get(addr, "/metrics").await;
        assert!(text.starts_with("HTTP/1.1 200") && text.contains(CONTENT_TYPE), "{text}");
        for line in [
            "# TYPE temu_svc_things counter",
            "temu_svc_things_total 7",
            "temu_svc_lost_total{robot=\"r1\"} 2",
            "# TYPE temu_svc_latency_seconds histogram",
            "temu_svc_latency_seconds_bucket{le=\"0.001\",stage=\"x\"} 1",
            "temu_svc_latency_seconds_bucket{le=\"0.01\",stage=\"x\"} 3",
            "temu_svc_latency_seconds_bucket{le=\"+Inf\",stage=\"x\"} 4",
            "temu_svc_latency_seconds_count{stage=\"x\"} 4",
            "# EOF",
        ] {
            assert!(text.contains(line), "no `{line}` in\n{text}");
        }
        assert!(get(addr, "/summary").await.contains("\"things\": 7"));
        assert!(get(addr, "/other").await.starts_with("HTTP/1.1 404"));

        // MAX_CONNECTIONS connections that never finish their request head hold every slot (connections
        // are accepted in arrival order): the next request is not served until one of them closes. The
        // negative needs a window; 300 ms is far longer than the answers above took, and far shorter
        // than HEADER_TIMEOUT, which would free a slot by itself.
        let mut idle = Vec::new();
        for _ in 0..MAX_CONNECTIONS {
            let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
            s.write_all(b"GET /metr").await.unwrap();
            idle.push(s);
        }
        let mut waiting = tokio::spawn(get(addr, "/metrics"));
        assert!(tokio::time::timeout(Duration::from_millis(300), &mut waiting).await.is_err(), "served with every slot taken");
        drop(idle.pop());
        let text = tokio::time::timeout(Duration::from_secs(30), waiting).await.expect("answered once a slot is free").unwrap();
        assert!(text.starts_with("HTTP/1.1 200"), "{text}");
        task.abort();
    }
}
