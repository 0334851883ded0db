//! `temu import rosbag`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::map::TopicMap;

#[derive(clap::Args, Debug)]
pub struct RosbagArgs {
    /// The bag: a rosbag2 folder (metadata.yaml and its .mcap or .db3 files) or one .mcap file.
    #[arg(long)]
    pub src: PathBuf,
    /// Output archive; must not exist or be empty.
    #[arg(long)]
    pub out: PathBuf,
    /// The topic map: a TOML file with a `[ros2]` table (the same file as `temu ingest --source ros2 --config`).
    #[arg(long)]
    pub map: PathBuf,
    /// Robot id for every topic (overrides the map's `robot` / `robots`).
    #[arg(long)]
    pub robot: Option<String>,
}

/// Reads the `[ros2]` table of `path` (other tables, such as `[zenoh]`, are
/// the ingest service's and ignored here). Errors name the file and the key.
pub fn load_map(path: &Path) -> Result<TopicMap> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading the topic map {}", path.display()))?;
    let mut doc: toml::Table = toml::from_str(&text).with_context(|| format!("{}: invalid TOML", path.display()))?;
    let table = doc.remove("ros2").with_context(|| format!("{}: no [ros2] table (the topic map)", path.display()))?;
    table.try_into().map_err(|e: toml::de::Error| anyhow::anyhow!("{}: `ros2`: {}", path.display(), e.to_string().trim_end()))
}

pub fn main(a: RosbagArgs) -> Result<()> {
    let mut map = load_map(&a.map)?;
    if let Some(r) = a.robot {
        map.robot = Some(r);
        map.robots.clear();
    }
    let checked = map.check().with_context(|| format!("{}: invalid topic map", a.map.display()))?;
    let report = crate::bag::import(&a.src, &a.out, checked)?;
    print!("{}", report.summary());
    println!("report: {}", a.out.join(crate::bag::REPORT_FILE).display());
    Ok(())
}
