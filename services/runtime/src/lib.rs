//! # temu-runtime: what every TEMU service shares
//!
//! Every service crate has the same shape: a `Config` (serde,
//! `deny_unknown_fields`) that embeds [`ZenohConfig`], and
//! `run(config, ctx: ServiceContext) -> Result<_>`. [`ServiceContext::start`]
//! opens the Zenoh session, declares the service's liveliness token
//! (`temu/v1/@service/<service>/<instance>`) and hands in the [`Shutdown`]
//! signal; a thin `main` (or `temu <service>`) wires the signal to
//! SIGINT/SIGTERM. Tests drive the same `run` with their own shutdown trigger.

pub mod certs;
pub mod cli;
pub mod config;
pub mod histogram;
pub mod intake;
pub mod malloc;
pub mod qos;
pub mod report;
pub mod shm;
pub mod shutdown;
pub mod supervise;
pub mod telemetry;

use anyhow::{Context, Result};
use temu_schemas::keys;
use zenoh::liveliness::LivelinessToken;
use zenoh::Session;

pub use config::{load_toml, ConfigError, Mode, TlsFiles, ZenohConfig};
pub use intake::{Inbound, Intake};
pub use shutdown::{Shutdown, ShutdownTrigger};

/// Converts a Zenoh error (boxed, not `std::error::Error + Sync` in all
/// versions) into anyhow.
pub fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// A running service's handles.
pub struct ServiceContext {
    pub session: Session,
    pub shutdown: Shutdown,
    pub service: String,
    pub instance: String,
    _token: LivelinessToken,
    transports_closed: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl ServiceContext {
    /// Opens the Zenoh session and announces the service.
    pub async fn start(service: &str, instance: Option<&str>, zenoh: &ZenohConfig, shutdown: Shutdown) -> Result<ServiceContext> {
        let instance = instance.map(str::to_string).unwrap_or_else(default_instance);
        let key = keys::liveliness_key(service, &instance).context("service liveliness key")?;
        let session = zenoh.open().await?;
        let token = session.liveliness().declare_token(key.clone()).await.map_err(zerr).context("declaring liveliness token")?;
        tracing::info!(service, instance = %instance, zid = %session.zid(), "service started");
        warn_if_alone(&session, zenoh, service);
        let transports_closed = count_closed_transports(&session, service).await?;
        Ok(ServiceContext { session, shutdown, service: service.to_string(), instance, _token: token, transports_closed })
    }

    /// Zenoh transports of this session that closed while it was open (a
    /// router or peer gone, restarted, or a link Zenoh closed itself when a
    /// `Block` message could not be queued for `wait_before_close`): what was
    /// in flight on such a transport is lost, though a client reconnects.
    pub fn transports_closed(&self) -> u64 {
        self.transports_closed.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Undeclares the liveliness token and closes the session.
    pub async fn close(self) -> Result<()> {
        let ServiceContext { session, _token, service, .. } = self;
        _token.undeclare().await.map_err(zerr)?;
        session.close().await.map_err(zerr)?;
        tracing::info!(service, "service stopped");
        Ok(())
    }
}

/// Counts (and logs) every transport of `session` that closes, for
/// [`ServiceContext::transports_closed`]. Under load on 2 cores, Zenoh 1.10
/// closed a service's transport to its router (`Unable to push non droppable
/// network message … Closing transport!`) and the windows in flight were lost
/// with nothing counting them (BENCHMARKS.md, 2026-12-22): counted here, a loss
/// like that shows in the service's summary and metrics.
async fn count_closed_transports(session: &Session, service: &str) -> Result<std::sync::Arc<std::sync::atomic::AtomicU64>> {
    use std::sync::atomic::{AtomicU64, Ordering};
    let closed = std::sync::Arc::new(AtomicU64::new(0));
    let (count, service) = (closed.clone(), service.to_string());
    // Zenoh can report one closure twice (seen: two events 5 ms apart for one peer): a closure counts
    // only for a transport this listener saw open (`history`: those open when it was declared too).
    let open: std::sync::Mutex<std::collections::HashSet<String>> = Default::default();
    session
        .info()
        .transport_events_listener()
        .history(true)
        .callback(move |ev| {
            let peer = ev.transport().zid().to_string();
            let mut open = open.lock().unwrap_or_else(|p| p.into_inner());
            match ev.kind() {
                zenoh::sample::SampleKind::Put => {
                    open.insert(peer);
                }
                zenoh::sample::SampleKind::Delete => {
                    if open.remove(&peer) {
                        let n = count.fetch_add(1, Ordering::Relaxed) + 1;
                        tracing::warn!(
                            service = %service,
                            peer = %peer,
                            closed = n,
                            "a Zenoh transport of this session closed: messages in flight on it, if any, are lost (a client reconnects to its router)"
                        );
                    }
                }
            }
        })
        .background()
        .await
        .map_err(zerr)
        .context("listening for the session's transport events")?;
    Ok(closed)
}

/// How long a service may have found no peer or router before it says so.
pub const ALONE_AFTER: std::time::Duration = std::time::Duration::from_secs(5);

/// After [`ALONE_AFTER`], if the session knows no router and no peer, says
/// so once — naming the mode, the scouting and the flag that connects it —
/// instead of running silently with no one to talk to.
fn warn_if_alone(session: &Session, zenoh: &ZenohConfig, service: &str) {
    let mode = zenoh.effective_mode();
    if mode == "router" {
        return;
    }
    let scouting = zenoh
        .to_zenoh()
        .ok()
        .and_then(|c| c.get_json("scouting/multicast/enabled").ok())
        .map(|v| if v == "true" { "multicast scouting on" } else { "multicast scouting off" })
        .unwrap_or("multicast scouting unknown");
    let (session, service) = (session.clone(), service.to_string());
    tokio::spawn(async move {
        tokio::time::sleep(ALONE_AFTER).await;
        if session.is_closed() {
            return;
        }
        let routers = session.info().routers_zid().await.count();
        let peers = session.info().peers_zid().await.count();
        if routers + peers == 0 {
            tracing::warn!(
                service,
                "found no peer or router after {} s (mode {mode}, {scouting}): nothing will reach this service. \
                 Start `temu router` and join it explicitly with `--mode client --connect tcp/ROUTER_HOST:7447 --no-multicast`",
                ALONE_AFTER.as_secs()
            );
        }
    });
}

/// `<host>-<pid>`, restricted to the characters a key chunk allows.
pub fn default_instance() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_else(|_| "host".into());
    let host: String =
        host.trim().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).take(40).collect();
    format!("{}-{}", if host.is_empty() { "host".into() } else { host }, std::process::id())
}

/// A TCP port on 127.0.0.1 that was free a moment ago (for tests and demos
/// that wire services together on loopback).
pub fn free_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Running subscriptions made by [`subscribe_all`]; dropping them (or
/// [`Subscriptions::stop`]) undeclares the subscribers.
pub struct Subscriptions {
    subs: std::sync::Mutex<Vec<zenoh::pubsub::Subscriber<()>>>,
    gate: Option<std::sync::Arc<inbox::Gate>>,
}

impl Subscriptions {
    /// Undeclares the subscribers (callbacks blocked on a full inbox return).
    pub fn stop(&self) {
        if let Some(g) = &self.gate {
            g.close();
        }
        self.subs.lock().unwrap_or_else(|p| p.into_inner()).clear();
    }
}

impl Drop for Subscriptions {
    fn drop(&mut self) {
        self.stop();
    }
}

pub mod inbox;
pub use inbox::{Bounds, FairBounds, FairInbox, Inbox};

/// `(key, payload)` of a sample: the item of [`subscribe_all`].
pub fn key_and_payload(_: usize, sample: &zenoh::sample::Sample) -> (String, Vec<u8>) {
    (sample.key_expr().as_str().to_string(), sample.payload().to_bytes().into_owned())
}

/// Subscribes to every selector; every sample becomes `item(selector index,
/// sample)` in one [`Inbox`] bounded by `bounds` — in messages and in payload
/// bytes. When it is full the subscriber's callback waits, and Zenoh applies
/// backpressure: nothing is dropped here. Each key's arrival order is kept.
pub async fn subscribe_bounded<T, F>(
    session: &Session,
    selectors: &[String],
    bounds: Bounds,
    item: F,
) -> Result<(Inbox<T>, Subscriptions)>
where
    T: Send + 'static,
    F: Fn(usize, &zenoh::sample::Sample) -> T + Clone + Send + Sync + 'static,
{
    let (gate, tx, inbox) = inbox::channel(bounds);
    let mut subs = Vec::with_capacity(selectors.len());
    for (i, sel) in selectors.iter().enumerate() {
        let (tx, item, gate) = (tx.clone(), item.clone(), gate.clone());
        let sub = session
            .declare_subscriber(sel.clone())
            .callback(move |sample| {
                let bytes = sample.payload().len() as u64;
                if gate.acquire(bytes) {
                    if tx.send((item(i, &sample), bytes)).is_err() {
                        gate.release(bytes);
                    }
                }
            })
            .await
            .map_err(zerr)
            .with_context(|| format!("subscribing to {sel}"))?;
        subs.push(sub);
    }
    Ok((inbox, Subscriptions { subs: std::sync::Mutex::new(subs), gate: Some(gate) }))
}

/// Subscribes to every selector; every sample goes, as `(key, payload)`, to
/// the lane of its robot (the key's third chunk, `temu/v1/<robot>/…`) of one
/// [`FairInbox`]: lanes are served in turn, and a robot whose lane is full
/// loses its own samples (counted per key, logged rate-limited), never
/// another's. The subscriber is never blocked.
pub async fn subscribe_fair(
    session: &Session,
    selectors: &[String],
    bounds: FairBounds,
    what: &'static str,
) -> Result<(FairInbox<(String, Vec<u8>)>, Subscriptions)> {
    let (shared, inbox) = inbox::fair_channel(bounds, what);
    let mut subs = Vec::with_capacity(selectors.len());
    for sel in selectors {
        let shared = shared.clone();
        let sub = session
            .declare_subscriber(sel.clone())
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let lane = temu_schemas::keys::robot_chunk(key).unwrap_or("");
                let payload = sample.payload().to_bytes().into_owned();
                let bytes = payload.len() as u64;
                shared.push(lane, key, (key.to_owned(), payload), bytes);
            })
            .await
            .map_err(zerr)
            .with_context(|| format!("subscribing to {sel}"))?;
        subs.push(sub);
    }
    Ok((inbox, Subscriptions { subs: std::sync::Mutex::new(subs), gate: None }))
}

/// Subscribes to every selector and forwards `(key, payload)` into one
/// [`Inbox`] of at most `queue` samples (and [`Bounds::DEFAULT_BYTES`]
/// payload bytes); when it is full, Zenoh applies backpressure — nothing is
/// dropped here.
pub async fn subscribe_all(session: &Session, selectors: &[String], queue: usize) -> Result<(Inbox<(String, Vec<u8>)>, Subscriptions)> {
    subscribe_bounded(session, selectors, Bounds::messages(queue), key_and_payload).await
}

/// [`subscribe_all`], forwarding what `item(selector index, sample)` makes
/// of each sample (e.g. the sample tagged with its subscription, or stamped
/// with its receive time as it arrives).
pub async fn subscribe_with<T, F>(session: &Session, selectors: &[String], queue: usize, item: F) -> Result<(Inbox<T>, Subscriptions)>
where
    T: Send + 'static,
    F: Fn(usize, &zenoh::sample::Sample) -> T + Clone + Send + Sync + 'static,
{
    subscribe_bounded(session, selectors, Bounds::messages(queue), item).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    async fn until(what: &str, mut ok: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(15);
        while !ok() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// A service's session counts the transports that close under it, once each: its router going away is
    /// one; the router back (the client reconnects) and gone again is a second.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_service_counts_the_transports_that_close_under_it() {
        let port = free_port().unwrap();
        let router_cfg = ZenohConfig::loopback(Some(port), &[]).with_mode(Mode::Router);
        let router = router_cfg.open().await.unwrap();
        let (_trigger, shutdown) = Shutdown::new();
        let client = ZenohConfig::loopback(None, &[port]).with_mode(Mode::Client);
        let ctx = ServiceContext::start("test", Some("transports"), &client, shutdown).await.unwrap();
        let session = ctx.session.clone();
        let routers = || zenoh::Wait::wait(session.info().routers_zid()).count();
        until("the router", || routers() == 1).await;
        assert_eq!(ctx.transports_closed(), 0, "nothing closed yet");
        router.close().await.unwrap();
        until("the closed transport to be counted", || ctx.transports_closed() >= 1).await;
        let router = router_cfg.open().await.unwrap();
        until("the client to reconnect", || routers() == 1).await;
        assert_eq!(ctx.transports_closed(), 1, "one closure, counted once");
        router.close().await.unwrap();
        until("the second closure to be counted", || ctx.transports_closed() >= 2).await;
        let n = ctx.transports_closed();
        ctx.close().await.unwrap();
        assert_eq!(n, 2, "two closures, each counted once");
    }
}
