//! rosbag2 bags → TEMU archives, with no ROS installation.
//!
//! A bag is a folder holding `metadata.yaml` and its storage files (`.mcap`,
//! rosbag2's default since Iron, or `.db3`, the sqlite3 storage before it),
//! or a single `.mcap` file. Storage files of a split bag (`name_0.mcap`,
//! `name_1.mcap`, …) are read in the order of their trailing index. MCAP is
//! read with Foxglove's `mcap` crate (chunked, zstd/lz4 compressed or not),
//! sqlite3 with `rusqlite` (its `topics` and `messages` tables, messages in
//! `timestamp` order).
//!
//! Each message of a topic the map names goes through the same
//! [`Converter`] as the live source; `stamp = "receive"` topics take the
//! bag's receive time (MCAP `log_time`, sqlite3 `timestamp`). The report
//! (`rosbag_import_report.json` in the archive) has, per topic, messages
//! read, written and skipped with their reasons, and the bag's topics the
//! map does not name.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use temu_archive::{ArchiveWriter, WriterOptions};
use temu_schemas::Message;

use crate::convert::{Converter, TopicReport};
use crate::map::{CheckedMap, RosType};

/// The import report's file name in the archive.
pub const REPORT_FILE: &str = "rosbag_import_report.json";

/// A storage file of a bag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    Mcap,
    Sqlite3,
}

/// The storage files of a bag (a folder or one `.mcap` file), in read order.
pub fn storage_files(src: &Path) -> Result<Vec<(PathBuf, Storage)>> {
    let kind = |p: &Path| match p.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Some(Storage::Mcap),
        Some("db3") => Some(Storage::Sqlite3),
        _ => None,
    };
    let meta = std::fs::metadata(src).with_context(|| format!("{}: no such bag", src.display()))?;
    if meta.is_file() {
        return match kind(src) {
            Some(k) => Ok(vec![(src.to_path_buf(), k)]),
            None => bail!("{}: not a bag (a folder with metadata.yaml, or a .mcap file)", src.display()),
        };
    }
    if !src.join("metadata.yaml").is_file() {
        bail!("{}: not a rosbag2 bag (no metadata.yaml)", src.display());
    }
    let mut files: Vec<(PathBuf, Storage)> = std::fs::read_dir(src)
        .with_context(|| format!("reading {}", src.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| kind(&p).map(|k| (p, k)))
        .collect();
    if files.is_empty() {
        bail!("{}: the bag has no .mcap or .db3 storage file", src.display());
    }
    // `name_<i>.<ext>`: order by the trailing index, then by name.
    let index = |p: &Path| -> (u64, String) {
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
        let i = stem.rsplit_once('_').and_then(|(_, i)| i.parse().ok()).unwrap_or(0);
        (i, stem)
    };
    files.sort_by_key(|(p, _)| index(p));
    Ok(files)
}

/// One message of a bag: topic, ROS type, receive time, CDR payload.
pub struct BagMessage<'a> {
    pub topic: &'a str,
    pub ty: &'a str,
    pub encoding: &'a str,
    pub log_time_ns: i64,
    pub data: &'a [u8],
}

/// Calls `f` for every message of an MCAP file, in file order.
pub fn read_mcap(path: &Path, mut f: impl FnMut(BagMessage<'_>) -> Result<()>) -> Result<()> {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};
    let mut file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut reader = LinearReader::new();
    let mut schemas: BTreeMap<u16, String> = BTreeMap::new();
    let mut channels: BTreeMap<u16, (String, String, String)> = BTreeMap::new();
    while let Some(event) = reader.next_event() {
        match event.with_context(|| format!("{}: invalid MCAP", path.display()))? {
            LinearReadEvent::ReadRequest(need) => {
                let n = file.read(reader.insert(need)).with_context(|| format!("reading {}", path.display()))?;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                match mcap::parse_record(opcode, data).with_context(|| format!("{}: invalid MCAP record", path.display()))? {
                    Record::Schema { header, .. } => {
                        schemas.insert(header.id, header.name);
                    }
                    Record::Channel(c) => {
                        let ty = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        channels.insert(c.id, (c.topic, ty, c.message_encoding));
                    }
                    Record::Message { header, data } => {
                        let Some((topic, ty, encoding)) = channels.get(&header.channel_id) else {
                            bail!("{}: message on undeclared channel {}", path.display(), header.channel_id);
                        };
                        f(BagMessage { topic, ty, encoding, log_time_ns: header.log_time as i64, data: &data })?;
                    }
                    _ => {}
                }
            }
        }
    }
    Ok(())
}

/// Calls `f` for every message of a rosbag2 sqlite3 file, in timestamp order.
pub fn read_sqlite3(path: &Path, mut f: impl FnMut(BagMessage<'_>) -> Result<()>) -> Result<()> {
    let db = rusqlite::Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
        .with_context(|| format!("opening {}", path.display()))?;
    let mut topics: BTreeMap<i64, (String, String, String)> = BTreeMap::new();
    {
        let mut q = db.prepare("SELECT id, name, type, serialization_format FROM topics").with_context(|| format!("{}: not a rosbag2 sqlite3 file", path.display()))?;
        let rows = q.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?, r.get::<_, String>(3)?)))?;
        for row in rows {
            let (id, name, ty, fmt) = row?;
            topics.insert(id, (name, ty, fmt));
        }
    }
    let mut q = db
        .prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
        .with_context(|| format!("{}: not a rosbag2 sqlite3 file", path.display()))?;
    let mut rows = q.query([])?;
    while let Some(row) = rows.next()? {
        let topic_id: i64 = row.get(0)?;
        let ts: i64 = row.get(1)?;
        let data = row.get_ref(2)?.as_blob().with_context(|| format!("{}: message data is not a blob", path.display()))?;
        let Some((topic, ty, encoding)) = topics.get(&topic_id) else {
            bail!("{}: message of unknown topic id {topic_id}", path.display());
        };
        f(BagMessage { topic, ty, encoding, log_time_ns: ts, data })?;
    }
    Ok(())
}

/// The import report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ImportReport {
    pub src: String,
    pub out: String,
    pub files: Vec<String>,
    /// Messages read from the bag (every topic).
    pub messages_read: u64,
    /// Messages written to the archive.
    pub messages_written: u64,
    /// Per mapped topic: read, written (`emitted`), held, dropped by reason.
    pub topics: BTreeMap<String, TopicReport>,
    /// Topics in the bag that the map does not name: type and message count.
    pub unmapped: BTreeMap<String, UnmappedTopic>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct UnmappedTopic {
    pub ty: String,
    pub messages: u64,
    /// Why it was not imported.
    pub reason: String,
}

impl ImportReport {
    pub fn summary(&self) -> String {
        let mut s = format!(
            "read {} messages from {} file(s); wrote {} to {}\n",
            self.messages_read,
            self.files.len(),
            self.messages_written,
            self.out
        );
        s += &crate::convert::report_lines(&self.topics, "written");
        for (t, u) in &self.unmapped {
            s += &format!("  {t} ({}): {} messages not imported ({})\n", u.ty, u.messages, u.reason);
        }
        s
    }
}

/// Imports the bag at `src` into a new archive `out` (which must not exist or
/// be empty).
pub fn import(src: &Path, out: &Path, map: CheckedMap) -> Result<ImportReport> {
    let files = storage_files(src)?;
    let source = serde_json::json!({"kind": "rosbag2", "src": src.display().to_string()});
    let mut writer = ArchiveWriter::create(out, WriterOptions::default(), source)?;
    let mut conv = Converter::new(map);
    let mut report = ImportReport { src: src.display().to_string(), out: out.display().to_string(), ..Default::default() };
    let mut msgs: Vec<Message> = Vec::new();
    let index = conv.map().topic_index();
    for (path, storage) in &files {
        report.files.push(path.display().to_string());
        let mut each = |m: BagMessage<'_>| -> Result<()> {
            report.messages_read += 1;
            let routed = index.get(m.topic);
            let unmapped = |reason: String| UnmappedTopic { ty: m.ty.to_string(), messages: 0, reason };
            let Some((robot, ty, routes)) = routed else {
                report.unmapped.entry(m.topic.to_string()).or_insert_with(|| unmapped("not in the topic map".into())).messages += 1;
                return Ok(());
            };
            if m.encoding != "cdr" {
                report.unmapped.entry(m.topic.to_string()).or_insert_with(|| unmapped(format!("serialization `{}` (cdr only)", m.encoding))).messages += 1;
                return Ok(());
            }
            let ty = *ty;
            if RosType::from_name(m.ty) != Some(ty) {
                report
                    .unmapped
                    .entry(m.topic.to_string())
                    .or_insert_with(|| unmapped(format!("the bag's type is {}, the map says {}", m.ty, ty.name())))
                    .messages += 1;
                return Ok(());
            }
            conv.accept(robot, m.topic, ty, routes, m.data, m.log_time_ns, &mut msgs);
            for msg in msgs.drain(..) {
                writer.write(robot, msg)?;
                report.messages_written += 1;
            }
            Ok(())
        };
        match storage {
            Storage::Mcap => read_mcap(path, &mut each)?,
            Storage::Sqlite3 => read_sqlite3(path, &mut each)?,
        }
    }
    writer.finish()?;
    report.topics = conv.reports().clone();
    for (topic, (_, ty, _)) in &index {
        report.topics.entry(topic.clone()).or_insert_with(|| TopicReport { ty: ty.name().into(), ..Default::default() });
    }
    let text = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join(REPORT_FILE), text).with_context(|| format!("writing {}", out.join(REPORT_FILE).display()))?;
    Ok(report)
}
