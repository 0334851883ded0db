//! Command-line pieces every service binary shares: the Zenoh flags, and the
//! one way a service process starts and stops.

use std::future::Future;
use std::path::PathBuf;

use anyhow::Result;

use crate::config::{Mode, TlsFiles, ZenohOverrides};
use crate::{ServiceContext, Shutdown, ZenohConfig};

/// Zenoh flags, flattened into each service's arguments; they override the
/// config file's `[zenoh]` table.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh mode: peer, client (of a router) or router.
    #[arg(long, value_parser = parse_mode)]
    pub mode: Option<Mode>,
    /// Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to (repeatable), e.g. tcp/192.168.1.10:7447.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Turn multicast scouting off (use explicit endpoints only).
    #[arg(long)]
    pub no_multicast: bool,
    /// A native Zenoh JSON5 config to start from (the flags and the TOML `[zenoh]` table override it).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    #[command(flatten)]
    pub tls: TlsArgs,
    /// User name for Zenoh user/password authentication; needs --password-file.
    #[arg(long, requires = "password_file")]
    pub user: Option<String>,
    /// File whose first line is the password (never given on the command line).
    #[arg(long, value_name = "FILE", requires = "user")]
    pub password_file: Option<PathBuf>,
    /// Service instance name in its liveliness token (default <host>-<pid>).
    #[arg(long)]
    pub instance: Option<String>,
}

/// An mTLS identity on the command line (the files `temu certs` makes).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TlsArgs {
    /// mTLS: the fleet CA certificate (PEM); needs --tls-cert and --tls-key.
    #[arg(long, value_name = "PEM", requires_all = ["tls_cert", "tls_key"])]
    pub tls_ca: Option<PathBuf>,
    /// mTLS: this process's certificate (PEM, made by `temu certs`).
    #[arg(long, value_name = "PEM", requires_all = ["tls_ca", "tls_key"])]
    pub tls_cert: Option<PathBuf>,
    /// mTLS: this process's private key (PEM).
    #[arg(long, value_name = "PEM", requires_all = ["tls_ca", "tls_cert"])]
    pub tls_key: Option<PathBuf>,
}

impl TlsArgs {
    /// The identity, when all three files are given (clap enforces all or none).
    pub fn files(&self) -> Option<TlsFiles> {
        match (&self.tls_ca, &self.tls_cert, &self.tls_key) {
            (Some(ca), Some(cert), Some(key)) => Some(TlsFiles { ca: ca.clone(), cert: cert.clone(), key: key.clone() }),
            _ => None,
        }
    }
}

fn parse_mode(s: &str) -> Result<Mode, String> {
    match s {
        "peer" => Ok(Mode::Peer),
        "client" => Ok(Mode::Client),
        "router" => Ok(Mode::Router),
        _ => Err(format!("unknown mode `{s}` (peer, client or router)")),
    }
}

impl ZenohArgs {
    pub fn overrides(&self) -> ZenohOverrides {
        let tls = self.tls.files();
        ZenohOverrides {
            mode: self.mode,
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            no_multicast: self.no_multicast,
            config_file: self.zenoh_config.clone(),
            tls,
            user: self.user.clone(),
            password_file: self.password_file.clone(),
        }
    }
}

/// A service config file flag.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArg {
    /// Service config (TOML); command-line flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// How a long-running service shows its figures (see [`crate::report`]).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ReportArgs {
    /// Serve Prometheus metrics (`GET /metrics`, OpenMetrics text) and the
    /// summary (`GET /summary`) on host:port (port 0 = any free port); off by default.
    #[arg(long, value_name = "ADDR")]
    pub prometheus: Option<String>,
    /// Write the summary JSON here at shutdown.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
}

impl ReportArgs {
    /// The flags over a config's `prometheus` and `summary`.
    pub fn apply(&self, prometheus: &mut Option<String>, summary: &mut Option<PathBuf>) {
        if self.prometheus.is_some() {
            prometheus.clone_from(&self.prometheus);
        }
        if self.summary.is_some() {
            summary.clone_from(&self.summary);
        }
    }
}

/// Runs a service process: tracing, a multi-threaded runtime, SIGINT/SIGTERM
/// as the shutdown signal, the Zenoh session and liveliness token, `body`, and
/// a clean close (token undeclared, session closed) whatever `body` returned.
pub fn run_service<T, F, Fut>(service: &str, zenoh: &ZenohConfig, instance: Option<&str>, body: F) -> Result<T>
where
    F: FnOnce(ServiceContext) -> Fut,
    Fut: Future<Output = (ServiceContext, Result<T>)>,
{
    crate::telemetry::init_tracing();
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let shutdown = Shutdown::on_signals();
        let ctx = ServiceContext::start(service, instance, zenoh, shutdown).await?;
        let (ctx, result) = body(ctx).await;
        let closed = ctx.close().await;
        let value = result?;
        closed?;
        Ok(value)
    })
}
