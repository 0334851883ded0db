//! `temu archive …`

use std::path::Path;

use anyhow::Result;
use temu_archive::Archive;
use temu_sim::LabelStats;

pub fn info(dir: &Path) -> Result<()> {
    let archive = Archive::open(dir)?;
    let m = archive.manifest();
    println!("archive {} (format {} v{}, schema v{}, written by {})", dir.display(), m.format, m.format_version, m.schema_version, m.created_by);
    println!("source: {}", m.source.get("kind").and_then(|k| k.as_str()).unwrap_or("unknown"));
    println!("| robot | stream | messages | segments | payload MB |");
    println!("|---|---|---:|---:|---:|");
    for (robot, summary) in &m.robots {
        for (stream, c) in &summary.streams {
            println!("| {robot} | {stream} | {} | {} | {:.1} |", c.messages, c.segments, c.payload_bytes as f64 / 1e6);
        }
    }
    let mut records = Vec::new();
    for robot in archive.robots()? {
        records.extend(archive.read_episodes(&robot)?);
    }
    println!("episodes: {}", records.len());
    if !records.is_empty() {
        crate::sim_cmd::print_label_stats(&LabelStats::of(&records));
    }
    Ok(())
}
