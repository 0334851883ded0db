//! `temu certs`: a fleet CA, one TLS identity per service role, and the
//! router's access control for that fleet (see `temu_runtime::certs`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use temu_runtime::certs::{make_fleet, CertsRequest};
use temu_schemas::keys::RobotId;

#[derive(Debug, clap::Args)]
pub struct CertsArgs {
    /// The fleet folder (made if missing; an existing CA in it is reused).
    #[arg(long)]
    pub out: PathBuf,
    /// An ingest identity for one robot (repeatable): common name temu-ingest-<ID>.
    #[arg(long = "robot", value_name = "ID")]
    pub robots: Vec<RobotId>,
    /// An ingest identity serving several robots (repeatable), NAME=ID,ID,… (one ROS 2 ingest for a fleet).
    #[arg(long = "ingest", value_name = "NAME=ID,ID")]
    pub ingest: Vec<String>,
    /// A DNS name or IP address clients dial the router by (repeatable; default localhost and 127.0.0.1).
    #[arg(long = "router-host", value_name = "HOST")]
    pub router_hosts: Vec<String>,
    /// A key expression of ROS 2 topics on Zenoh that ingest identities may subscribe to (repeatable).
    #[arg(long = "ros2-key", value_name = "KEYEXPR")]
    pub ros2_keys: Vec<String>,
    /// A key expression the inference service may publish ROS 2 alerts on (repeatable).
    #[arg(long = "ros2-alert-key", value_name = "KEYEXPR")]
    pub ros2_alert_keys: Vec<String>,
    /// Validity of the certificates made, days.
    #[arg(long, default_value_t = 365)]
    pub days: u32,
    /// Replace identities that exist (the CA is never replaced).
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: CertsArgs) -> Result<()> {
    let mut ingest: Vec<(String, Vec<RobotId>)> = a.robots.iter().map(|r| (r.as_str().to_string(), vec![r.clone()])).collect();
    for spec in &a.ingest {
        let (name, ids) = spec.split_once('=').with_context(|| format!("--ingest `{spec}`: expected NAME=ID,ID"))?;
        let robots = ids
            .split(',')
            .filter(|s| !s.is_empty())
            .map(|s| RobotId::new(s.to_string()).map_err(|e| anyhow::anyhow!("--ingest `{spec}`: {e}")))
            .collect::<Result<Vec<_>>>()?;
        ingest.push((name.to_string(), robots));
    }
    let req = CertsRequest {
        dir: a.out.clone(),
        ingest,
        router_hosts: a.router_hosts,
        ros2_keys: a.ros2_keys,
        ros2_alert_keys: a.ros2_alert_keys,
        days: a.days,
        force: a.force,
    };
    let rep = make_fleet(&req)?;
    if rep.ca_created {
        println!("made the fleet CA: {}", a.out.join("ca.pem").display());
    }
    for cn in &rep.created {
        println!("made {cn}: {}", a.out.join(cn).display());
    }
    for cn in &rep.kept {
        println!("kept {cn}");
    }
    println!("router config with the fleet's access control: {}", a.out.join("router.json5").display());
    Ok(())
}
