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
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// The `[zenoh]` table of every service config.
///
/// Defaults work on one machine with no router: peer mode with multicast
/// scouting, so services started in different shells find each other. On a
/// robot network, point services at a router (`mode = "client"`,
/// `connect = ["tcp/router-host:7447"]`) and turn scouting off; see `deploy/`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    pub mode: Mode,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/192.168.1.10:7447`.
    pub connect: Vec<String>,
    /// Multicast scouting (peer discovery on the LAN).
    pub multicast_scouting: bool,
    /// A native Zenoh JSON5 config file to start from; the fields above are
    /// applied on top of it.
    pub config_file: Option<PathBuf>,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        ZenohConfig { mode: Mode::Peer, listen: Vec::new(), connect: Vec::new(), multicast_scouting: true, config_file: None }
    }
}

impl ZenohConfig {
    /// A loopback-only config: TCP on `listen`, connecting to `connect`, no
    /// scouting (what tests and single-machine demos with fixed ports use).
    pub fn loopback(listen: Option<u16>, connect: &[u16]) -> ZenohConfig {
        ZenohConfig {
            mode: Mode::Peer,
            listen: listen.map(|p| vec![format!("tcp/127.0.0.1:{p}")]).unwrap_or_default(),
            connect: connect.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect(),
            multicast_scouting: false,
            config_file: None,
        }
    }

    /// The Zenoh config these settings describe.
    pub fn to_zenoh(&self) -> Result<zenoh::Config> {
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, key: &str, value: String| {
            c.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config `{key}` = {value}: {e}"))
        };
        set(&mut c, "mode", format!("\"{}\"", self.mode.as_str()))?;
        if !self.listen.is_empty() || self.config_file.is_none() {
            set(&mut c, "listen/endpoints", serde_json::to_string(&self.listen)?)?;
        }
        if !self.connect.is_empty() || self.config_file.is_none() {
            set(&mut c, "connect/endpoints", serde_json::to_string(&self.connect)?)?;
        }
        set(&mut c, "scouting/multicast/enabled", self.multicast_scouting.to_string())?;
        Ok(c)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        let cfg = self.to_zenoh()?;
        zenoh::open(cfg)
            .await
            .map_err(crate::zerr)
            .with_context(|| format!("opening zenoh session (mode {}, listen {:?}, connect {:?})", self.mode.as_str(), self.listen, self.connect))
    }

    /// Applies command-line overrides.
    pub fn apply(&mut self, o: &ZenohOverrides) {
        if let Some(m) = o.mode {
            self.mode = m;
        }
        if !o.listen.is_empty() {
            self.listen = o.listen.clone();
        }
        if !o.connect.is_empty() {
            self.connect = o.connect.clone();
        }
        if o.no_multicast {
            self.multicast_scouting = false;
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
        assert_eq!((s.rate, s.zenoh.mode, s.zenoh.multicast_scouting), (2.0, Mode::Client, false));
        s.zenoh.to_zenoh().unwrap();
    }

    #[test]
    fn bad_endpoints_are_refused() {
        let z = ZenohConfig { listen: vec!["nonsense".into()], ..ZenohConfig::default() };
        assert!(z.to_zenoh().is_err());
    }
}
