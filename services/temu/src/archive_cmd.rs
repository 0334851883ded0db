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

/// `check` found problems (already printed).
#[derive(Debug)]
pub struct ProblemsFound;

impl std::fmt::Display for ProblemsFound {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("problems found")
    }
}

impl std::error::Error for ProblemsFound {}

pub fn check(dir: &Path) -> Result<()> {
    let rep = temu_archive::repair::check(dir)?;
    println!("{}: {} segments, {} messages read back", dir.display(), rep.segments, rep.messages);
    if rep.findings.is_empty() {
        println!("ok: every segment reads back whole; nothing left over");
        return Ok(());
    }
    for f in &rep.findings {
        println!("problem: {f}");
    }
    println!("{} problems; `temu archive recover {}` salvages interrupted recordings", rep.findings.len(), dir.display());
    Err(ProblemsFound.into())
}

pub fn recover(dir: &Path) -> Result<()> {
    let props = temu_archive::writer_properties(1, 8192)?;
    let rep = temu_archive::repair::recover(dir, &props)?;
    println!(
        "recovered {}: {} write-ahead logs converted ({} messages salvaged, {} bytes of torn tail dropped, {} frames kept aside in part-N.quarantine files), {} half-written files removed, {} episodes added; manifest rewritten",
        dir.display(),
        rep.logs_converted,
        rep.messages_salvaged,
        rep.tail_bytes_dropped,
        rep.frames_quarantined,
        rep.leftovers_removed,
        rep.episodes_added
    );
    for (log, why) in &rep.logs_failed {
        println!("not recovered (kept): {}: {why}", log.display());
    }
    if !rep.logs_failed.is_empty() {
        anyhow::bail!("{} write-ahead logs could not be recovered; they are kept as they were", rep.logs_failed.len());
    }
    Ok(())
}
