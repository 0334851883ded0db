//! `temu router`: a Zenoh router in-process, for robot networks without a
//! `zenohd` installation. Services connect to it in client mode.

use anyhow::Result;
use temu_runtime::{zerr, Mode, Shutdown, ZenohConfig};

#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    /// Endpoint to listen on (repeatable).
    #[arg(long = "listen", value_name = "ENDPOINT", default_value = "tcp/0.0.0.0:7447")]
    pub listen: Vec<String>,
    /// Other routers to connect to (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Turn multicast scouting off.
    #[arg(long)]
    pub no_multicast: bool,
}

pub fn run(args: RouterArgs) -> Result<()> {
    let cfg = ZenohConfig {
        mode: Mode::Router,
        listen: args.listen,
        connect: args.connect,
        multicast_scouting: !args.no_multicast,
        config_file: None,
    };
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let mut shutdown = Shutdown::on_signals();
        let session = cfg.open().await?;
        tracing::info!(zid = %session.zid(), listen = ?cfg.listen, "router running");
        shutdown.wait().await;
        session.close().await.map_err(zerr)?;
        Ok(())
    })
}
