//! Service configuration: TOML files with `deny_unknown_fields`, and the Zenoh
//! session settings every service embeds as its `[zenoh]` table.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A config file that cannot be used; the message names the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: `{key}` {problem}")]
    Invalid { path: PathBuf, key: String, problem: String },
}

/// Reads a TOML config file into `T`. Unknown keys, wrong types and missing
/// required keys are errors naming the file, the key and the line.
pub fn load_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
    toml::from_str(&text).map_err(|e| ConfigError::Parse { path: path.to_path_buf(), message: e.to_string().trim_end().to_string() })
}

/// Zenoh session role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Talks to other peers directly (and through routers it connects to).
    #[default]
    Peer,
    /// Talks only through the router(s) in `connect`.
    Client,
    /// Routes for others (what `temu router` runs).
    Router,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// Every session TEMU opens ([`ZenohConfig::to_zenoh`]) has Zenoh's implicit
/// shared-memory pool (*transport optimization*: each payload ≥ 3 KB sent from
/// the heap copied into a 16 MiB pool of the session) turned off, whatever a
/// config file says. Zenoh 1.10 allocates in that pool with its *unsafe*
/// garbage collection (`zenoh-transport` `common/shm/interop.rs`:
/// `GarbageCollect<…, ConstBool<false>>`), which also reclaims chunks whose
/// watchdog lapsed — no holder confirmed them within the 100-ms validation
/// period, as happens to a reader starved of CPU — while a reader still holds
/// them, and a chunk's generation is never advanced, so the reader cannot tell:
/// it reads the next payload written there (read off Zenoh's source: the one
/// allocation in it that can reuse a chunk a reader holds). Seen at 32 robots with both models
/// on 2 cores (BENCHMARKS.md, 2026-12-22): the windowing service's pool full,
/// its windows sent from the heap through that pool, and the inference service
/// got windows that did not decode (`bad magic`) and windows of other ends
/// (`jumped back in time`). Payloads TEMU puts in its own pools
/// ([`crate::shm::ShmPool`], safe collection: only chunks no one holds) still
/// cross in shared memory; everything else crosses as bytes.
///
/// In a router (`temu router`, and the shipped `router.json5` files, which
/// say so for a router started from them) it matters a second way: with it
/// on, a router that forwards a payload which came as bytes — from another
/// host, or from a publisher whose pool was full — copies it into a pool of
/// its own first, and every local subscriber then maps that pool too: +17 MB
/// resident in each of them, once, from a stall onwards (measured: metrics
/// SIGSTOPped for 8 s under 8 robots ×4, RELIABILITY.md).
pub const NO_SHM_PROMOTION: (&str, bool) = ("transport/shared_memory/transport_optimization/enabled", false);

/// The `[zenoh]` table of every service config.
///
/// Every field is optional, so that one precedence holds for each setting:
/// **command-line flag > this table > `config_file` > TEMU's default**.
/// TEMU's defaults (used only where neither the table nor a `config_file`
/// says anything) work on one machine with no router: peer mode, multicast
/// scouting, no listen or connect endpoints. On a robot network, point
/// services at a router (`mode = "client"`, `connect = ["tls/router-host:7447"]`)
/// with scouting off, and give them their TLS identity; see `deploy/secure/`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// Session role (default peer).
    pub mode: Option<Mode>,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`, `tls/0.0.0.0:7447`.
    pub listen: Option<Vec<String>>,
    /// Endpoints to connect to, e.g. `tls/192.168.1.10:7447`.
    pub connect: Option<Vec<String>>,
    /// Multicast scouting (peer discovery on the LAN; default on).
    pub multicast_scouting: Option<bool>,
    /// A native Zenoh JSON5 config file to start from; the keys above, when
    /// set, override it; where it is silent, Zenoh's own defaults apply.
    pub config_file: Option<PathBuf>,
    /// This service's TLS identity (mTLS: the fleet CA, its certificate, its key).
    pub tls: Option<TlsFiles>,
    /// User name for Zenoh's user/password authentication.
    pub user: Option<String>,
    /// File holding the password (first line); never the password itself.
    pub password_file: Option<PathBuf>,
    /// Zenoh shared memory with processes of this host (default on, Zenoh's
    /// own default): large payloads — windows, which the windowing service
    /// writes into shared memory, and any message over 3 KB — cross to a
    /// local peer or router as a reference instead of bytes on the socket.
    /// Links to other hosts carry the bytes as always. Off: every payload
    /// goes over the socket.
    pub shared_memory: Option<bool>,
}

/// The files of one TLS identity (PEM): what `temu certs` writes per service.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    /// The fleet CA's certificate: peers' certificates must chain to it.
    pub ca: PathBuf,
    /// This identity's certificate (its common name is what the ACL keys on).
    pub cert: PathBuf,
    /// This identity's private key.
    pub key: PathBuf,
}

impl ZenohConfig {
    /// A loopback-only config: TCP on `listen`, connecting to `connect`, no
    /// scouting (what tests and single-machine demos with fixed ports use).
    pub fn loopback(listen: Option<u16>, connect: &[u16]) -> ZenohConfig {
        ZenohConfig {
            mode: Some(Mode::Peer),
            listen: Some(listen.map(|p| vec![format!("tcp/127.0.0.1:{p}")]).unwrap_or_default()),
            connect: Some(connect.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect()),
            multicast_scouting: Some(false),
            ..ZenohConfig::default()
        }
    }

    /// This config in another mode (e.g. `loopback(..).with_mode(Mode::Client)`).
    pub fn with_mode(mut self, mode: Mode) -> ZenohConfig {
        self.mode = Some(mode);
        self
    }

    /// The Zenoh config these settings describe.
    pub fn to_zenoh(&self) -> Result<zenoh::Config> {
        let from_file = self.config_file.is_some();
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, key: &str, value: String| {
            c.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config `{key}` = {value}: {e}"))
        };
        // A setting is written when the table (or a flag) gives it, or, without a config file, as TEMU's default.
        match (self.mode, from_file) {
            (Some(m), _) => set(&mut c, "mode", format!("\"{}\"", m.as_str()))?,
            (None, false) => set(&mut c, "mode", "\"peer\"".into())?,
            (None, true) => {}
        }
        for (key, value) in [("listen/endpoints", &self.listen), ("connect/endpoints", &self.connect)] {
            match (value, from_file) {
                (Some(v), _) => set(&mut c, key, serde_json::to_string(v)?)?,
                (None, false) => set(&mut c, key, "[]".into())?,
                (None, true) => {}
            }
        }
        match (self.multicast_scouting, from_file) {
            (Some(b), _) => set(&mut c, "scouting/multicast/enabled", b.to_string())?,
            (None, false) => set(&mut c, "scouting/multicast/enabled", "true".into())?,
            (None, true) => {}
        }
        if let Some(b) = self.shared_memory {
            set(&mut c, "transport/shared_memory/enabled", b.to_string())?;
        }
        // Always, config file or not: see [`NO_SHM_PROMOTION`].
        let (key, value) = NO_SHM_PROMOTION;
        set(&mut c, key, value.to_string())?;
        if let Some(t) = &self.tls {
            for (what, p) in [("tls.ca", &t.ca), ("tls.cert", &t.cert), ("tls.key", &t.key)] {
                if !p.is_file() {
                    anyhow::bail!("zenoh `{what}`: {} is not a readable file", p.display());
                }
            }
            let path = |p: &PathBuf| serde_json::to_string(&p.display().to_string());
            set(&mut c, "transport/link/tls/root_ca_certificate", path(&t.ca)?)?;
            // The same identity on both sides of a link: a service that listens (a router,
            // a peer) presents it to those who dial it, and to those it dials.
            set(&mut c, "transport/link/tls/listen_certificate", path(&t.cert)?)?;
            set(&mut c, "transport/link/tls/listen_private_key", path(&t.key)?)?;
            set(&mut c, "transport/link/tls/connect_certificate", path(&t.cert)?)?;
            set(&mut c, "transport/link/tls/connect_private_key", path(&t.key)?)?;
            set(&mut c, "transport/link/tls/enable_mtls", "true".into())?;
            set(&mut c, "transport/link/tls/close_link_on_expiration", "true".into())?;
        }
        match (&self.user, &self.password_file) {
            (Some(user), Some(pf)) => {
                let text = std::fs::read_to_string(pf).map_err(|e| anyhow::anyhow!("zenoh `password_file` {}: {e}", pf.display()))?;
                let password = text.lines().next().unwrap_or_default().trim_end_matches('\r');
                if password.is_empty() {
                    anyhow::bail!("zenoh `password_file` {}: the first line (the password) is empty", pf.display());
                }
                set(&mut c, "transport/auth/usrpwd/user", serde_json::to_string(user)?)?;
                set(&mut c, "transport/auth/usrpwd/password", serde_json::to_string(password)?)?;
            }
            (Some(_), None) => anyhow::bail!("zenoh `user` is set without `password_file`"),
            (None, Some(_)) => anyhow::bail!("zenoh `password_file` is set without `user`"),
            (None, None) => {}
        }
        Ok(c)
    }

    /// The effective mode (for messages): the table's, the config file's, or peer.
    pub fn effective_mode(&self) -> String {
        match (self.mode, self.to_zenoh()) {
            (Some(m), _) => m.as_str().to_string(),
            (None, Ok(c)) => c.get_json("mode").map(|m| m.trim_matches('"').to_string()).unwrap_or_else(|_| "peer".into()),
            (None, Err(_)) => "peer".into(),
        }
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        let cfg = self.to_zenoh()?;
        zenoh::open(cfg).await.map_err(crate::zerr).with_context(|| {
            format!("opening zenoh session (mode {}, listen {:?}, connect {:?})", self.effective_mode(), self.listen, self.connect)
        })
    }

    /// Applies command-line overrides (they win over the table and the config file).
    pub fn apply(&mut self, o: &ZenohOverrides) {
        if let Some(m) = o.mode {
            self.mode = Some(m);
        }
        if !o.listen.is_empty() {
            self.listen = Some(o.listen.clone());
        }
        if !o.connect.is_empty() {
            self.connect = Some(o.connect.clone());
        }
        if o.no_multicast {
            self.multicast_scouting = Some(false);
        }
        if let Some(f) = &o.config_file {
            self.config_file = Some(f.clone());
        }
        if let Some(t) = &o.tls {
            self.tls = Some(t.clone());
        }
        if let Some(u) = &o.user {
            self.user = Some(u.clone());
        }
        if let Some(p) = &o.password_file {
            self.password_file = Some(p.clone());
        }
    }
}

/// Command-line overrides of [`ZenohConfig`] (flattened into each service's CLI).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ZenohOverrides {
    pub mode: Option<Mode>,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub no_multicast: bool,
    pub config_file: Option<PathBuf>,
    pub tls: Option<TlsFiles>,
    pub user: Option<String>,
    pub password_file: Option<PathBuf>,
}

/// Loads a service config: the file if given, else defaults.
pub fn load_or_default<T: DeserializeOwned + Default>(path: Option<&Path>) -> Result<T, ConfigError> {
    match path {
        Some(p) => load_toml(p),
        None => Ok(T::default()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    struct Svc {
        zenoh: ZenohConfig,
        rate: f64,
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("svc.toml");
        std::fs::write(&p, "rate = 2.0\n[zenoh]\nmode = \"client\"\nconect = [\"tcp/1.2.3.4:7447\"]\n").unwrap();
        let e = load_toml::<Svc>(&p).unwrap_err().to_string();
        assert!(e.contains("svc.toml") && e.contains("conect"), "{e}");
        std::fs::write(&p, "[zenoh]\nmode = \"satellite\"\n").unwrap();
        let e = load_toml::<Svc>(&p).unwrap_err().to_string();
        assert!(e.contains("satellite"), "{e}");
        let e = load_toml::<Svc>(&dir.path().join("missing.toml")).unwrap_err().to_string();
        assert!(e.contains("missing.toml"), "{e}");
        std::fs::write(&p, "rate = 2.0\n[zenoh]\nmode = \"client\"\nconnect = [\"tcp/127.0.0.1:7447\"]\nmulticast_scouting = false\n").unwrap();
        let s: Svc = load_toml(&p).unwrap();
        assert_eq!((s.rate, s.zenoh.mode, s.zenoh.multicast_scouting), (2.0, Some(Mode::Client), Some(false)));
        s.zenoh.to_zenoh().unwrap();
    }

    /// One precedence for every setting: flag > TOML table > config_file > TEMU default.
    #[test]
    fn precedence_flag_table_file_default() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("client.json5");
        std::fs::write(&file, r#"{ mode: "client", connect: { endpoints: ["tcp/10.1.1.1:7447"] }, scouting: { multicast: { enabled: false } } }"#).unwrap();
        let get = |z: &ZenohConfig, k: &str| z.to_zenoh().unwrap().get_json(k).unwrap();
        // TEMU's defaults where nothing is said.
        let none = ZenohConfig::default();
        assert_eq!((get(&none, "mode"), get(&none, "scouting/multicast/enabled"), get(&none, "connect/endpoints")), ("\"peer\"".into(), "true".into(), "[]".into()));
        // The file's values where the table is silent (a client config stays a non-multicasting client).
        let mut z = ZenohConfig { config_file: Some(file.clone()), ..Default::default() };
        assert_eq!(get(&z, "mode"), "\"client\"");
        assert_eq!(get(&z, "scouting/multicast/enabled"), "false");
        assert_eq!(get(&z, "connect/endpoints"), r#"["tcp/10.1.1.1:7447"]"#);
        assert_eq!(z.effective_mode(), "client");
        // The table over the file.
        z.mode = Some(Mode::Peer);
        z.connect = Some(vec!["tcp/10.2.2.2:7447".into()]);
        z.multicast_scouting = Some(true);
        assert_eq!((get(&z, "mode"), get(&z, "scouting/multicast/enabled")), ("\"peer\"".into(), "true".into()));
        assert_eq!(get(&z, "connect/endpoints"), r#"["tcp/10.2.2.2:7447"]"#);
        // Flags over the table.
        z.apply(&ZenohOverrides { mode: Some(Mode::Client), connect: vec!["tcp/10.3.3.3:7447".into()], no_multicast: true, ..Default::default() });
        assert_eq!((get(&z, "mode"), get(&z, "scouting/multicast/enabled")), ("\"client\"".into(), "false".into()));
        assert_eq!(get(&z, "connect/endpoints"), r#"["tcp/10.3.3.3:7447"]"#);
    }

    /// Zenoh's implicit pool (unsafe reclamation, [`NO_SHM_PROMOTION`]) is off in every session, even where a
    /// config file turns it on; shared memory itself stays on unless `shared_memory = false`.
    #[test]
    fn the_implicit_shared_memory_pool_is_always_off() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("z.json5");
        std::fs::write(&file, r#"{ transport: { shared_memory: { enabled: true, transport_optimization: { enabled: true } } } }"#).unwrap();
        let (key, value) = NO_SHM_PROMOTION;
        assert!(!value);
        for z in [ZenohConfig::default(), ZenohConfig { config_file: Some(file), ..Default::default() }] {
            let c = z.to_zenoh().unwrap();
            assert_eq!(c.get_json(key).unwrap(), "false", "{z:?}");
            assert_eq!(c.get_json("transport/shared_memory/enabled").unwrap(), "true", "{z:?}");
        }
    }

    #[test]
    fn tls_and_password_settings() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["ca.pem", "c.pem", "k.pem"] {
            std::fs::write(dir.path().join(f), "x").unwrap();
        }
        let tls = TlsFiles { ca: dir.path().join("ca.pem"), cert: dir.path().join("c.pem"), key: dir.path().join("k.pem") };
        let pw = dir.path().join("pw");
        std::fs::write(&pw, "s3cret\n").unwrap();
        let z = ZenohConfig { tls: Some(tls.clone()), user: Some("infer".into()), password_file: Some(pw.clone()), ..Default::default() };
        let c = z.to_zenoh().unwrap();
        assert_eq!(c.get_json("transport/link/tls/enable_mtls").unwrap(), "true");
        assert!(c.get_json("transport/link/tls/connect_certificate").unwrap().contains("c.pem"));
        assert_eq!(c.get_json("transport/auth/usrpwd/password").unwrap(), "\"s3cret\"");
        let e = ZenohConfig { user: Some("u".into()), ..Default::default() }.to_zenoh().unwrap_err().to_string();
        assert!(e.contains("password_file"), "{e}");
        let missing = TlsFiles { key: dir.path().join("nope.pem"), ..tls };
        let e = ZenohConfig { tls: Some(missing), ..Default::default() }.to_zenoh().unwrap_err().to_string();
        assert!(e.contains("tls.key") && e.contains("nope.pem"), "{e}");
    }

    #[test]
    fn bad_endpoints_are_refused() {
        let z = ZenohConfig { listen: Some(vec!["nonsense".into()]), ..ZenohConfig::default() };
        assert!(z.to_zenoh().is_err());
    }
}
