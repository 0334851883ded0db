//! A fleet's TLS identities and the router's access control, made with
//! `rcgen` (no openssl): what `temu certs` writes.
//!
//! Layout of a fleet folder:
//!
//! ```text
//! DIR/ca.pem  ca.key          the fleet CA (key 0600)
//! DIR/<cn>/cert.pem key.pem   one identity per service role; <cn> is its common name
//! DIR/fleet.json              who is in the fleet (roles, robots per ingest identity, router names)
//! DIR/access_control.json5    the router's `access_control` section for that fleet
//! DIR/router.json5            a complete router config: mTLS listener + that section
//! ```
//!
//! Common names: `temu-router`, `temu-window`, `temu-infer`, `temu-metrics`,
//! `temu-recorder`, `temu-alerts` (an alert consumer such as a robot
//! controller), `temu-operator` (the only identity allowed on
//! `temu/v1/@control/**`), and `temu-ingest-<name>` per ingest process —
//! one robot (`<name>` = its id) or the list of robots one ROS 2 ingest serves.
//! The ACL keys on these names; `default_permission` is `deny`.

use std::collections::BTreeMap;
use std::net::IpAddr;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use serde::{Deserialize, Serialize};
use serde_json::json;
use temu_schemas::keys::RobotId;

/// The service roles with one identity each (ingest identities are per robot set).
pub const SERVICE_ROLES: [&str; 7] = ["router", "window", "infer", "metrics", "recorder", "alerts", "operator"];

/// The common name of a role's identity.
pub fn common_name(role: &str) -> String {
    format!("temu-{role}")
}

/// The common name of an ingest identity.
pub fn ingest_name(name: &str) -> String {
    format!("temu-ingest-{name}")
}

/// Who is in the fleet (`fleet.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fleet {
    /// Ingest identity name → the robots it may publish for.
    pub ingest: BTreeMap<String, Vec<RobotId>>,
    /// DNS names and IP addresses the router's certificate carries (what clients dial).
    pub router_hosts: Vec<String>,
    /// Key expressions (ROS 2 topics on Zenoh) ingest identities may subscribe to.
    pub ros2_keys: Vec<String>,
    /// Key expressions the inference service may publish ROS 2 alerts on.
    pub ros2_alert_keys: Vec<String>,
}

/// What [`make_fleet`] is asked to do.
#[derive(Debug, Clone, Default)]
pub struct CertsRequest {
    pub dir: PathBuf,
    /// Ingest identities to add: name → robots (a single robot: its own id).
    pub ingest: Vec<(String, Vec<RobotId>)>,
    pub router_hosts: Vec<String>,
    pub ros2_keys: Vec<String>,
    pub ros2_alert_keys: Vec<String>,
    pub days: u32,
    /// Replace identities that exist (never the CA).
    pub force: bool,
}

/// What [`make_fleet`] did.
#[derive(Debug, Clone, Default)]
pub struct CertsReport {
    pub created: Vec<String>,
    pub kept: Vec<String>,
    pub ca_created: bool,
}

/// Writes `bytes` to `path`, mode 0600 for keys (set at creation, so never readable by others).
fn write_file(path: &Path, bytes: &[u8], secret: bool) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    if secret {
        o.mode(0o600);
    }
    let mut f = o.open(path).with_context(|| format!("writing {}", path.display()))?;
    f.write_all(bytes).with_context(|| format!("writing {}", path.display()))?;
    if secret {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
    }
    Ok(())
}

fn ca_params() -> Result<CertificateParams> {
    let mut p = CertificateParams::new(Vec::<String>::new())?;
    p.distinguished_name.push(DnType::CommonName, "TEMU fleet CA");
    p.distinguished_name.push(DnType::OrganizationName, "TEMU");
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    Ok(p)
}

/// The fleet CA of `dir`: loaded when it exists, else made (10 years).
pub fn load_or_make_ca(dir: &Path) -> Result<(Issuer<'static, KeyPair>, bool)> {
    let (cert, key) = (dir.join("ca.pem"), dir.join("ca.key"));
    if cert.exists() || key.exists() {
        let kp = KeyPair::from_pem(&std::fs::read_to_string(&key).with_context(|| format!("reading {}", key.display()))?)
            .with_context(|| format!("{}: not a PEM private key", key.display()))?;
        let pem = std::fs::read_to_string(&cert).with_context(|| format!("reading {}", cert.display()))?;
        let issuer = Issuer::from_ca_cert_pem(&pem, kp).with_context(|| format!("{}: not a CA certificate", cert.display()))?;
        return Ok((issuer, false));
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let kp = KeyPair::generate()?;
    let mut p = ca_params()?;
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::minutes(5);
    p.not_after = now + time::Duration::days(3650);
    let c = p.self_signed(&kp)?;
    write_file(&key, kp.serialize_pem().as_bytes(), true)?;
    write_file(&cert, c.pem().as_bytes(), false)?;
    Ok((Issuer::new(p, kp), true))
}

/// Issues one identity signed by `ca`, valid `[not_before, not_after]`,
/// with `hosts` as subject alternative names (DNS names or IP addresses).
pub fn issue(
    ca: &Issuer<'_, KeyPair>,
    cn: &str,
    hosts: &[String],
    not_before: time::OffsetDateTime,
    not_after: time::OffsetDateTime,
) -> Result<(String, String)> {
    let kp = KeyPair::generate()?;
    let mut p = CertificateParams::new(Vec::<String>::new())?;
    p.distinguished_name.push(DnType::CommonName, cn);
    p.distinguished_name.push(DnType::OrganizationName, "TEMU");
    for h in hosts {
        p.subject_alt_names.push(match h.parse::<IpAddr>() {
            Ok(ip) => SanType::IpAddress(ip),
            Err(_) => SanType::DnsName(h.clone().try_into().with_context(|| format!("`{h}` is not a DNS name or IP address"))?),
        });
    }
    // Every identity both dials (client auth) and may be dialled (server auth).
    p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature, KeyUsagePurpose::KeyEncipherment];
    p.not_before = not_before;
    p.not_after = not_after;
    let c = p.signed_by(&kp, ca)?;
    Ok((c.pem(), kp.serialize_pem()))
}

/// Makes (or extends) the fleet in `req.dir`; see the module doc.
pub fn make_fleet(req: &CertsRequest) -> Result<CertsReport> {
    let dir = &req.dir;
    let (ca, ca_created) = load_or_make_ca(dir)?;
    let fleet_path = dir.join("fleet.json");
    let mut fleet: Fleet = match std::fs::read(&fleet_path) {
        Ok(b) => serde_json::from_slice(&b).with_context(|| format!("{}: not a fleet file", fleet_path.display()))?,
        Err(_) => Fleet::default(),
    };
    if !req.router_hosts.is_empty() {
        fleet.router_hosts = req.router_hosts.clone();
    }
    if fleet.router_hosts.is_empty() {
        fleet.router_hosts = vec!["localhost".into(), "127.0.0.1".into()];
    }
    for k in &req.ros2_keys {
        if !fleet.ros2_keys.contains(k) {
            fleet.ros2_keys.push(k.clone());
        }
    }
    for k in &req.ros2_alert_keys {
        if !fleet.ros2_alert_keys.contains(k) {
            fleet.ros2_alert_keys.push(k.clone());
        }
    }
    let now = time::OffsetDateTime::now_utc();
    let (nb, na) = (now - time::Duration::minutes(5), now + time::Duration::days(i64::from(req.days.max(1))));
    let mut report = CertsReport { ca_created, ..Default::default() };
    let mut wanted: Vec<(String, Vec<String>, bool)> = SERVICE_ROLES
        .iter()
        .map(|r| (common_name(r), if *r == "router" { fleet.router_hosts.clone() } else { vec![] }, false))
        .collect();
    for (name, robots) in &req.ingest {
        if RobotId::new(name.clone()).is_err() {
            bail!("ingest identity `{name}`: 1-64 characters of [A-Za-z0-9_-]");
        }
        if robots.is_empty() {
            bail!("ingest identity `{name}` serves no robot");
        }
        fleet.ingest.insert(name.clone(), robots.clone());
        wanted.push((ingest_name(name), vec![], true));
    }
    for (cn, hosts, requested) in wanted {
        let d = dir.join(&cn);
        let exists = d.join("cert.pem").exists() || d.join("key.pem").exists();
        if exists && !req.force {
            if requested {
                bail!("{}: the identity {cn} exists; give --force to replace it", d.display());
            }
            report.kept.push(cn);
            continue;
        }
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        let (cert, key) = issue(&ca, &cn, &hosts, nb, na)?;
        write_file(&d.join("key.pem"), key.as_bytes(), true)?;
        write_file(&d.join("cert.pem"), cert.as_bytes(), false)?;
        report.created.push(cn);
    }
    write_file(&fleet_path, serde_json::to_string_pretty(&fleet)?.as_bytes(), false)?;
    let acl = access_control(&fleet);
    write_file(&dir.join("access_control.json5"), serde_json::to_string_pretty(&acl)?.as_bytes(), false)?;
    let router = router_config(dir, &acl);
    write_file(&dir.join("router.json5"), serde_json::to_string_pretty(&router)?.as_bytes(), false)?;
    Ok(report)
}

/// A complete router config for the fleet in `dir`: router mode, an mTLS
/// QUIC listener on 0.0.0.0:7447, no scouting, the fleet's access control.
///
/// QUIC, not `tls/`: Zenoh 1.10's TLS link reads and writes one rustls stream
/// from two tasks through an `UnsafeCell` (eclipse-zenoh/zenoh#2557); seen
/// here as a router aborting ("memory allocation of 140024389670976 bytes
/// failed" in rustls) when a client disconnected mid-write. The QUIC link has
/// separate send and receive streams and the same certificate checks, mTLS
/// and common names for the ACL.
pub fn router_config(dir: &Path, acl: &serde_json::Value) -> serde_json::Value {
    let abs = |p: PathBuf| std::fs::canonicalize(&p).unwrap_or(p).display().to_string();
    let id = dir.join(common_name("router"));
    let mut router = json!({
        "mode": "router",
        "listen": {"endpoints": ["quic/0.0.0.0:7447"]},
        "scouting": {"multicast": {"enabled": false}, "gossip": {"enabled": false}},
        "transport": {
            "link": {"tls": {
                "root_ca_certificate": abs(dir.join("ca.pem")),
                "listen_certificate": abs(id.join("cert.pem")),
                "listen_private_key": abs(id.join("key.pem")),
                "enable_mtls": true,
                "close_link_on_expiration": true,
            }},
        },
        "access_control": acl,
    });
    // The router forwards payloads as they come.
    let (key, value) = crate::config::NO_SHM_PROMOTION;
    let mut at = &mut router;
    for part in key.split('/') {
        at = at.as_object_mut().expect("objects all the way down").entry(part).or_insert_with(|| json!({}));
    }
    *at = json!(value);
    router
}

/// One ACL rule: these messages, in this flow, on these keys, allowed.
fn rule(id: &str, messages: &[&str], flows: &[&str], keys: &[String]) -> serde_json::Value {
    json!({"id": id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys})
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// The services that answer a summary queryable (`crate::report`).
const SUMMARY_SERVICES: [&str; 5] = ["ingest", "window", "infer", "recorder", "metrics"];

/// The router's `access_control` section for `fleet`: `default_permission`
/// deny; per role, what it may send (ingress at the router) and receive
/// (egress); keyed on certificate common names.
///
/// - ingest `<name>`: put on `temu/v1/<robot>/sensor/*` and
///   `temu/v1/<robot>/episode/events` of its robots only (and subscribe to
///   the fleet's `ros2_keys`);
/// - window: subscribe to sensors and events, put windows, declare and answer
///   `temu/v1/*/window/spec` (and the onset model's `window/onset`,
///   `window/onset/spec`);
/// - infer: subscribe to windows and episode events (not sensor data), query the window spec, put
///   predictions and alerts (both models': `prediction[/onset]`,
///   `alert/slip`, `alert/slipping`; and `ros2_alert_keys`), declare and answer its
///   reload queryable `temu/v1/@control/infer/*/reload`;
/// - every service (ingest, window, infer, recorder, metrics): declare and
///   answer its summary queryable `temu/v1/@control/<service>/*/summary`
///   (asked only by the operator);
/// - recorder: subscribe to sensors and events; metrics: sensors, events,
///   predictions, alerts; alerts consumers: predictions and alerts;
/// - operator: query `temu/v1/@control/**` (the only one), subscribe to and
///   query liveliness, subscribe to everything under `temu/v1/`;
/// - every role: its own liveliness token `temu/v1/@service/<service>/*`.
pub fn access_control(fleet: &Fleet) -> serde_json::Value {
    let sensors = strs(&["temu/v1/*/sensor/*", "temu/v1/*/episode/events"]);
    let events = strs(&["temu/v1/*/episode/events"]);
    // Both models' keys: the predictive one's and the slip-onset one's (`window/onset`, `alert/slipping`).
    let windows = strs(&["temu/v1/*/window", "temu/v1/*/window/onset"]);
    let spec = strs(&["temu/v1/*/window/spec", "temu/v1/*/window/onset/spec"]);
    let outputs = strs(&["temu/v1/*/prediction", "temu/v1/*/alert/slip", "temu/v1/*/prediction/onset", "temu/v1/*/alert/slipping"]);
    let reload = strs(&["temu/v1/@control/infer/*/reload"]);
    let sub = ["declare_subscriber"];
    let put = ["put"];
    let mut rules = vec![
        // Receiving what one subscribes to: the put leaves the router towards the subscriber.
        rule("sensors-in", &sub, &["ingress"], &sensors),
        rule("sensors-out", &put, &["egress"], &sensors),
        rule("events-in", &sub, &["ingress"], &events),
        rule("events-out", &put, &["egress"], &events),
        rule("windows-in", &sub, &["ingress"], &windows),
        rule("windows-out", &put, &["egress"], &windows),
        rule("outputs-in", &sub, &["ingress"], &outputs),
        rule("outputs-out", &put, &["egress"], &outputs),
        rule("window-pub", &["put", "declare_queryable", "reply"], &["ingress"], &[windows.clone(), spec.clone()].concat()),
        rule("window-spec-in", &["query"], &["egress"], &spec),
        rule("infer-pub", &put, &["ingress"], &[outputs.clone(), fleet.ros2_alert_keys.clone()].concat()),
        rule("infer-spec", &["query"], &["ingress"], &spec),
        rule("infer-spec-reply", &["reply"], &["egress"], &spec),
        rule("infer-reload", &["declare_queryable", "reply"], &["ingress"], &reload),
        rule("infer-reload-query", &["query"], &["egress"], &reload),
        rule("operator-control", &["query"], &["ingress"], &strs(&["temu/v1/@control/**"])),
        rule("operator-control-reply", &["reply"], &["egress"], &strs(&["temu/v1/@control/**"])),
        // `**` never matches a verbatim chunk such as `@service` or `@control`: those are named.
        rule(
            "operator-watch",
            &["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"],
            &["ingress"],
            &strs(&["temu/v1/**", "temu/v1/@service/**"]),
        ),
        rule("operator-watch-out", &["put", "liveliness_token", "reply"], &["egress"], &strs(&["temu/v1/**", "temu/v1/@service/**"])),
        // Declarations every role may see (so publishers know their subscribers and queriers their queryables).
        rule("declarations-out", &["declare_subscriber", "declare_queryable"], &["egress"], &strs(&["temu/v1/**", "temu/v1/@control/**"])),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    let role_subject = |cn: String| json!({"id": cn, "cert_common_names": [cn]});
    // The operator's tools (`temu model reload`, `temu alerts`, …) announce themselves under their own names.
    let token = |service: &str| {
        let key = if service == "operator" { "temu/v1/@service/*/*".to_string() } else { format!("temu/v1/@service/{service}/*") };
        rule(&format!("token-{service}"), &["liveliness_token"], &["ingress"], &[key])
    };
    // Every service answers `temu/v1/@control/<service>/<instance>/summary`; only the operator may ask.
    let summary = |service: &str| {
        let key = vec![format!("temu/v1/@control/{service}/*/summary")];
        [
            rule(&format!("summary-{service}"), &["declare_queryable", "reply"], &["ingress"], &key),
            rule(&format!("summary-{service}-query"), &["query"], &["egress"], &key),
        ]
    };
    let mut add = |subject: &str, service: &str, own: Vec<&str>, extra: Vec<serde_json::Value>, rules: &mut Vec<serde_json::Value>| {
        let t = token(service);
        let tid = t["id"].as_str().unwrap_or_default().to_string();
        if !rules.iter().any(|r| r["id"] == t["id"]) {
            rules.push(t);
        }
        let mut ids: Vec<String> = own.into_iter().map(str::to_string).collect();
        if SUMMARY_SERVICES.contains(&service) {
            for r in summary(service) {
                ids.push(r["id"].as_str().unwrap_or_default().to_string());
                if !rules.iter().any(|x| x["id"] == r["id"]) {
                    rules.push(r);
                }
            }
        }
        ids.push(tid);
        ids.push("declarations-out".into());
        for r in extra {
            ids.push(r["id"].as_str().unwrap_or_default().to_string());
            rules.push(r);
        }
        subjects.push(role_subject(subject.to_string()));
        policies.push(json!({"id": format!("policy-{subject}"), "rules": ids, "subjects": [subject]}));
    };
    add(&common_name("window"), "window", vec!["sensors-in", "sensors-out", "window-pub", "window-spec-in"], vec![], &mut rules);
    add(
        &common_name("infer"),
        "infer",
        vec!["windows-in", "windows-out", "events-in", "events-out", "infer-pub", "infer-spec", "infer-spec-reply", "infer-reload", "infer-reload-query"],
        vec![],
        &mut rules,
    );
    add(&common_name("recorder"), "recorder", vec!["sensors-in", "sensors-out"], vec![], &mut rules);
    add(&common_name("metrics"), "metrics", vec!["sensors-in", "sensors-out", "outputs-in", "outputs-out"], vec![], &mut rules);
    add(&common_name("alerts"), "alerts", vec!["outputs-in", "outputs-out"], vec![], &mut rules);
    add(
        &common_name("operator"),
        "operator",
        vec!["operator-control", "operator-control-reply", "operator-watch", "operator-watch-out"],
        vec![],
        &mut rules,
    );
    for (name, robots) in &fleet.ingest {
        let cn = ingest_name(name);
        let keys: Vec<String> =
            robots.iter().flat_map(|r| [format!("temu/v1/{}/sensor/*", r.as_str()), format!("temu/v1/{}/episode/events", r.as_str())]).collect();
        let mut extra = vec![rule(&format!("ingest-{name}-put"), &put, &["ingress"], &keys)];
        if !fleet.ros2_keys.is_empty() {
            extra.push(rule(&format!("ingest-{name}-ros2-sub"), &sub, &["ingress"], &fleet.ros2_keys));
            extra.push(rule(&format!("ingest-{name}-ros2-in"), &put, &["egress"], &fleet.ros2_keys));
        }
        add(&cn, "ingest", vec![], extra, &mut rules);
    }
    // Rules with no keys (no ROS 2 alert keys configured) are left out: an empty list is invalid.
    let empty: Vec<String> = rules.iter().filter(|r| r["key_exprs"].as_array().is_some_and(|a| a.is_empty())).filter_map(|r| r["id"].as_str().map(str::to_string)).collect();
    rules.retain(|r| !empty.iter().any(|e| r["id"] == e.as_str()));
    for p in &mut policies {
        if let Some(ids) = p["rules"].as_array_mut() {
            ids.retain(|i| !empty.iter().any(|e| i == e.as_str()));
        }
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fleet_is_made_once_and_extended_by_one_command() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("fleet");
        let r0 = RobotId::new("r0").unwrap();
        let req = CertsRequest { dir: d.clone(), ingest: vec![("r0".into(), vec![r0.clone()])], days: 30, ..Default::default() };
        let rep = make_fleet(&req).unwrap();
        assert!(rep.ca_created);
        assert_eq!(rep.created.len(), SERVICE_ROLES.len() + 1);
        use std::os::unix::fs::PermissionsExt;
        for k in ["ca.key", "temu-router/key.pem", "temu-ingest-r0/key.pem"] {
            assert_eq!(std::fs::metadata(d.join(k)).unwrap().permissions().mode() & 0o777, 0o600, "{k}");
        }
        // Again: refused without --force.
        let e = make_fleet(&req).unwrap_err().to_string();
        assert!(e.contains("--force"), "{e}");
        // Adding a robot: one command, the CA and the other identities kept, the ACL names both.
        let ca = std::fs::read(d.join("ca.pem")).unwrap();
        let r1 = RobotId::new("r1").unwrap();
        let rep = make_fleet(&CertsRequest { dir: d.clone(), ingest: vec![("r1".into(), vec![r1])], days: 30, ..Default::default() }).unwrap();
        assert_eq!(rep.created, vec!["temu-ingest-r1"]);
        assert!(!rep.ca_created);
        assert_eq!(std::fs::read(d.join("ca.pem")).unwrap(), ca);
        let acl = std::fs::read_to_string(d.join("access_control.json5")).unwrap();
        assert!(acl.contains("temu/v1/r0/sensor/*") && acl.contains("temu/v1/r1/sensor/*"));
        let router = std::fs::read_to_string(d.join("router.json5")).unwrap();
        let cfg: serde_json::Value = serde_json::from_str(&router).unwrap();
        assert_eq!(cfg["access_control"]["default_permission"], "deny");
        // Zenoh itself accepts the router config, ACL included.
        zenoh::Config::from_file(d.join("router.json5")).unwrap();
    }
}
