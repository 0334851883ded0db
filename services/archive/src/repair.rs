//! Checking an archive, recovering what a crash left, and deriving the
//! manifest and the episodes table from the segments.
//!
//! `check` reads every final segment in full (a file that opens but whose
//! pages are damaged is found too) and lists leftovers; `recover` converts
//! write-ahead logs, removes half-built files, adds missing episodes and
//! rewrites the manifest. Recovery is idempotent.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use temu_schemas::archive::{self, Manifest, StreamCount};
use temu_schemas::episodes::{self, EpisodeRecord};
use temu_schemas::keys::RobotId;
use temu_schemas::{batches, EpisodeEvent, Message, Stream};

use crate::reader::{list_segments, read_episodes_dir, read_stream_dir};
use crate::wal::{convert_wal, read_wal};
use crate::writer::{next_free_index, publish, write_manifest};
use crate::{io_err, ArchiveError, Result};

/// One thing `check` found wrong.
#[derive(Debug, Clone, PartialEq)]
pub enum Finding {
    NoManifest,
    BadManifest(String),
    /// A final segment that does not read back whole.
    BadSegment { path: PathBuf, detail: String },
    /// A write-ahead log a crash left: `frames` are salvageable.
    OpenLog { path: PathBuf, frames: u64, tail_bytes: u64 },
    /// A half-written temporary file.
    Leftover(PathBuf),
    /// The manifest disagrees with the segments.
    CountMismatch { robot: String, stream: String, manifest: u64, files: u64 },
    /// Episodes in the events stream missing from the episodes table.
    MissingEpisodes { robot: String, count: usize },
}

impl std::fmt::Display for Finding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Finding::NoManifest => write!(f, "no manifest.json (a recording that did not stop cleanly?): run `temu archive recover`"),
            Finding::BadManifest(d) => write!(f, "manifest.json: {d}"),
            Finding::BadSegment { path, detail } => write!(f, "{}: unreadable segment: {detail}", path.display()),
            Finding::OpenLog { path, frames, tail_bytes } => write!(
                f,
                "{}: write-ahead log of an interrupted recording: {frames} messages recoverable, {tail_bytes} bytes of torn tail",
                path.display()
            ),
            Finding::Leftover(p) => write!(f, "{}: half-written temporary file", p.display()),
            Finding::CountMismatch { robot, stream, manifest, files } => {
                write!(f, "{robot}/{stream}: manifest says {manifest} messages, segments hold {files}")
            }
            Finding::MissingEpisodes { robot, count } => {
                write!(f, "{robot}: {count} episodes in the events stream are missing from the episodes table")
            }
        }
    }
}

/// What `check` saw.
#[derive(Debug, Clone, Default)]
pub struct CheckReport {
    pub segments: u64,
    pub messages: u64,
    pub findings: Vec<Finding>,
}

/// What `recover` did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecoverReport {
    pub logs_converted: u64,
    pub messages_salvaged: u64,
    pub tail_bytes_dropped: u64,
    /// Frames kept aside in `part-<N>.quarantine` files (corrupt inside a log, or poison).
    pub frames_quarantined: u64,
    pub leftovers_removed: u64,
    pub episodes_added: u64,
    /// Logs that could not be converted (kept on disk, untouched) and why;
    /// recovery goes on with the others.
    pub logs_failed: Vec<(PathBuf, String)>,
}

/// Robot partitions of `root`, sorted.
fn robot_dirs(root: &Path) -> Result<Vec<(RobotId, PathBuf)>> {
    let mut out = Vec::new();
    let rd = match std::fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) => return Err(io_err(root)(e)),
    };
    for e in rd {
        let e = e.map_err(io_err(root))?;
        if let Some(id) = archive::parse_partition(&e.file_name().to_string_lossy(), "robot") {
            if let Ok(id) = RobotId::new(id) {
                out.push((id, e.path()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Every file of a folder, by kind.
struct DirFiles {
    wals: Vec<PathBuf>,
    temps: Vec<PathBuf>,
}

fn classify(dir: &Path) -> Result<DirFiles> {
    let mut d = DirFiles { wals: Vec::new(), temps: Vec::new() };
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(d),
        Err(e) => return Err(io_err(dir)(e)),
    };
    for e in rd {
        let e = e.map_err(io_err(dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if archive::parse_wal_segment_name(&name).is_some() {
            d.wals.push(e.path());
        } else if archive::parse_temp_segment_name(&name).is_some() {
            d.temps.push(e.path());
        }
    }
    d.wals.sort();
    d.temps.sort();
    Ok(d)
}

/// Row count and payload bytes of a segment, from its footer alone.
pub(crate) fn footer_counts(path: &Path) -> Result<(u64, u64)> {
    let file = File::open(path).map_err(io_err(path))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|cause| ArchiveError::Parquet { path: path.to_path_buf(), cause })?;
    let meta = b.metadata().file_metadata();
    let payload = meta
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == archive::PAYLOAD_BYTES_KEY))
        .and_then(|k| k.value.as_deref())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    Ok((meta.num_rows().max(0) as u64, payload))
}

/// Recomputes the manifest's counts from the segment files.
pub fn scan_counts(root: &Path) -> Result<BTreeMap<String, archive::RobotSummary>> {
    let mut robots = BTreeMap::new();
    for (robot, _) in robot_dirs(root)? {
        let mut summary = archive::RobotSummary::default();
        for stream in Stream::ALL {
            let segs = list_segments(&archive::stream_dir(root, &robot, stream))?;
            if segs.is_empty() {
                continue;
            }
            let mut c = StreamCount::default();
            for s in &segs {
                let (rows, payload) = footer_counts(s)?;
                c.messages += rows;
                c.payload_bytes += payload;
                c.segments += 1;
            }
            summary.streams.insert(stream.name().to_string(), c);
        }
        for s in list_segments(&archive::episodes_dir(root, &robot))? {
            summary.episodes += footer_counts(&s)?.0;
        }
        robots.insert(robot.to_string(), summary);
    }
    Ok(robots)
}

/// Reads a whole segment to prove it is intact; returns its row count.
fn read_segment_fully(path: &Path, stream: Option<Stream>) -> std::result::Result<u64, String> {
    let file = File::open(path).map_err(|e| e.to_string())?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).and_then(|b| b.build()).map_err(|e| e.to_string())?;
    let mut rows = 0u64;
    for batch in reader {
        let batch = batch.map_err(|e| e.to_string())?;
        match stream {
            Some(s) => {
                batches::from_record_batch(s, &batch).map_err(|e| e.to_string())?;
            }
            None => {
                episodes::episodes_from_batch(&batch).map_err(|e| e.to_string())?;
            }
        }
        rows += batch.num_rows() as u64;
    }
    Ok(rows)
}

/// Events of a robot's archive grouped into episode records.
fn episodes_from_events(root: &Path, robot: &RobotId) -> Result<Vec<EpisodeRecord>> {
    let mut by_episode: BTreeMap<u64, Vec<EpisodeEvent>> = BTreeMap::new();
    for m in read_stream_dir(&archive::stream_dir(root, robot, Stream::Events), Stream::Events)? {
        if let Message::Event(e) = m {
            by_episode.entry(e.episode).or_default().push(e);
        }
    }
    Ok(by_episode.values().filter_map(|evs| EpisodeRecord::from_events(evs).ok()).collect())
}

fn existing_episode_ids(root: &Path, robot: &RobotId) -> Result<BTreeSet<u64>> {
    Ok(read_episodes_dir(&archive::episodes_dir(root, robot))?.into_iter().map(|r| r.episode).collect())
}

/// Adds to the robot's episodes table every episode its events stream has and
/// the table lacks, as a new segment. Returns how many were added. An episode
/// already in the table is never rewritten.
pub fn sync_episodes(root: &Path, robot: &RobotId, props: &WriterProperties) -> Result<u64> {
    let have = existing_episode_ids(root, robot)?;
    let missing: Vec<EpisodeRecord> =
        episodes_from_events(root, robot)?.into_iter().filter(|r| !have.contains(&r.episode)).collect();
    if missing.is_empty() {
        return Ok(0);
    }
    let dir = archive::episodes_dir(root, robot);
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    let index = next_free_index(&dir)?;
    let temp = dir.join(archive::temp_segment_name(index));
    let batch = episodes::episodes_to_batch(&missing).map_err(|cause| ArchiveError::Arrow { path: dir.clone(), cause })?;
    let file = File::options().write(true).create_new(true).open(&temp).map_err(io_err(&temp))?;
    let mut w = ArrowWriter::try_new(file, episodes::episodes_schema(), Some(props.clone()))
        .map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
    w.write(&batch).map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
    let file = w.into_inner().map_err(|cause| ArchiveError::Parquet { path: temp.clone(), cause })?;
    file.sync_all().map_err(io_err(&temp))?;
    drop(file);
    publish(&temp, &dir.join(archive::segment_name(index)))?;
    Ok(missing.len() as u64)
}

/// Rewrites `manifest.json` from the segments, keeping the existing manifest's
/// source (or using `source` for a new one).
pub fn refresh_manifest(root: &Path, source: serde_json::Value) -> Result<Manifest> {
    let path = root.join(archive::MANIFEST_FILE);
    let existing: Option<Manifest> = std::fs::read(&path).ok().and_then(|b| serde_json::from_slice(&b).ok());
    let mut m = Manifest::new(format!("temu {}", env!("CARGO_PKG_VERSION")), existing.map(|e| e.source).unwrap_or(source));
    m.robots = scan_counts(root)?;
    write_manifest(root, &m)?;
    Ok(m)
}

/// Checks an archive; never changes it.
pub fn check(root: &Path) -> Result<CheckReport> {
    if !root.is_dir() {
        return Err(ArchiveError::Layout { path: root.to_path_buf(), detail: "not a folder".into() });
    }
    let mut rep = CheckReport::default();
    let manifest: Option<Manifest> = match std::fs::read(root.join(archive::MANIFEST_FILE)) {
        Ok(b) => match serde_json::from_slice(&b) {
            Ok(m) => Some(m),
            Err(e) => {
                rep.findings.push(Finding::BadManifest(e.to_string()));
                None
            }
        },
        Err(_) => {
            rep.findings.push(Finding::NoManifest);
            None
        }
    };
    for (robot, _) in robot_dirs(root)? {
        for stream in Stream::ALL {
            let dir = archive::stream_dir(root, &robot, stream);
            let mut rows = 0u64;
            for seg in list_segments(&dir)? {
                rep.segments += 1;
                match read_segment_fully(&seg, Some(stream)) {
                    Ok(n) => rows += n,
                    Err(detail) => rep.findings.push(Finding::BadSegment { path: seg, detail }),
                }
            }
            rep.messages += rows;
            let files = classify(&dir)?;
            for wal in files.wals {
                match read_wal(&wal, |_, _| Ok(())) {
                    Ok(scan) => rep.findings.push(Finding::OpenLog { path: wal, frames: scan.frames, tail_bytes: scan.tail_bytes }),
                    Err(e) => rep.findings.push(Finding::BadSegment { path: wal, detail: e.to_string() }),
                }
            }
            rep.findings.extend(files.temps.into_iter().map(Finding::Leftover));
            if let Some(m) = &manifest {
                let listed = m.robots.get(robot.as_str()).and_then(|r| r.streams.get(stream.name())).map(|c| c.messages).unwrap_or(0);
                if listed != rows {
                    rep.findings.push(Finding::CountMismatch {
                        robot: robot.to_string(),
                        stream: stream.name().into(),
                        manifest: listed,
                        files: rows,
                    });
                }
            }
        }
        let edir = archive::episodes_dir(root, &robot);
        for seg in list_segments(&edir)? {
            rep.segments += 1;
            if let Err(detail) = read_segment_fully(&seg, None) {
                rep.findings.push(Finding::BadSegment { path: seg, detail });
            }
        }
        rep.findings.extend(classify(&edir)?.temps.into_iter().map(Finding::Leftover));
        let have = existing_episode_ids(root, &robot).unwrap_or_default();
        let missing = episodes_from_events(root, &robot)?.iter().filter(|r| !have.contains(&r.episode)).count();
        if missing > 0 {
            rep.findings.push(Finding::MissingEpisodes { robot: robot.to_string(), count: missing });
        }
    }
    Ok(rep)
}

/// Salvages what an interrupted recording left: converts every write-ahead
/// log's valid prefix into its segment, removes half-written temporary files,
/// adds missing episodes and rewrites the manifest.
pub fn recover(root: &Path, props: &WriterProperties) -> Result<RecoverReport> {
    let mut rep = RecoverReport::default();
    for (robot, _) in robot_dirs(root)? {
        for stream in Stream::ALL {
            let dir = archive::stream_dir(root, &robot, stream);
            let files = classify(&dir)?;
            for wal in &files.wals {
                let scan = match convert_wal(wal, props) {
                    Ok((scan, _)) => scan,
                    Err(e) => {
                        tracing::error!(log = %wal.display(), "write-ahead log not recovered (kept): {e}");
                        rep.logs_failed.push((wal.clone(), e.to_string()));
                        continue;
                    }
                };
                rep.logs_converted += 1;
                rep.messages_salvaged += scan.frames;
                rep.tail_bytes_dropped += scan.tail_bytes;
                rep.frames_quarantined += scan.quarantined;
                tracing::info!(log = %wal.display(), frames = scan.frames, tail_bytes = scan.tail_bytes, quarantined = scan.quarantined, "recovered write-ahead log");
            }
            // Temporaries without a log are half-written conversions or writes
            // whose source is gone: nothing in them is readable. (Those of a
            // log that failed are its own half-built conversion: also removed;
            // the log itself is the truth and is kept.)
            for t in classify(&dir)?.temps {
                std::fs::remove_file(&t).map_err(io_err(&t))?;
                rep.leftovers_removed += 1;
            }
        }
        let edir = archive::episodes_dir(root, &robot);
        for t in classify(&edir)?.temps {
            std::fs::remove_file(&t).map_err(io_err(&t))?;
            rep.leftovers_removed += 1;
        }
        rep.episodes_added += sync_episodes(root, &robot, props)?;
    }
    refresh_manifest(root, serde_json::json!({"kind": "record"}))?;
    Ok(rep)
}
