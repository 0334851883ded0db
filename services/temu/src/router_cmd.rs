//! `temu router`: a Zenoh router in-process, for robot networks without a
//! `zenohd` installation. Services connect to it in client mode.

use std::path::PathBuf;

use anyhow::Result;
use temu_runtime::cli::TlsArgs;
use temu_runtime::{zerr, Mode, Shutdown, ZenohConfig};

#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    /// Endpoint to listen on (repeatable), e.g. quic/0.0.0.0:7447 with --tls-* (mTLS over QUIC).
    #[arg(long = "listen", value_name = "ENDPOINT", default_value = "tcp/0.0.0.0:7447")]
    pub listen: Vec<String>,
    /// Other routers to connect to (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Turn multicast scouting off.
    #[arg(long)]
    pub no_multicast: bool,
    /// A native Zenoh JSON5 config to start from, e.g. deploy/secure/router.json5 with its
    /// `access_control` section (the flags above override its mode, endpoints and scouting).
    /// Without one the router forwards payloads as they come, never copying one into shared
    /// memory of its own (`transport_optimization` off, as in the shipped router configs).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    #[command(flatten)]
    pub tls: TlsArgs,
    /// User/password authentication: the dictionary of accepted `user:password` lines.
    #[arg(long, value_name = "FILE")]
    pub users: Option<PathBuf>,
}

/// How often the router hands the pages of drained queues back to the OS.
const TRIM_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

pub fn run(args: RouterArgs) -> Result<()> {
    let tls = args.tls.files();
    let cfg = ZenohConfig {
        mode: Some(Mode::Router),
        listen: Some(args.listen),
        connect: Some(args.connect),
        multicast_scouting: Some(!args.no_multicast),
        config_file: args.zenoh_config,
        tls,
        ..ZenohConfig::default()
    };
    // `to_zenoh` turns the implicit shared-memory pool off (`NO_SHM_PROMOTION`), config file or not.
    let mut zc = cfg.to_zenoh()?;
    if let Some(users) = &args.users {
        if !users.is_file() {
            anyhow::bail!("--users {}: not a readable file", users.display());
        }
        zc.insert_json5("transport/auth/usrpwd/dictionary_file", &serde_json::to_string(&users.display().to_string())?)
            .map_err(|e| anyhow::anyhow!("--users: {e}"))?;
    }
    // Before the runtime's threads start: a router's heap is its queues, which
    // fill while a subscriber is slow and drain after; see `release_free_memory`.
    temu_runtime::malloc::tune_for_long_runs();
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let mut shutdown = Shutdown::on_signals();
        let session = zenoh::open(zc).await.map_err(zerr)?;
        tracing::info!(zid = %session.zid(), listen = ?cfg.listen, "router running");
        let mut trim = tokio::time::interval(TRIM_EVERY);
        loop {
            tokio::select! {
                _ = shutdown.wait() => break,
                _ = trim.tick() => temu_runtime::malloc::release_free_memory(),
            }
        }
        session.close().await.map_err(zerr)?;
        Ok(())
    })
}
