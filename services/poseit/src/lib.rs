//! # temu-poseit: import of the real PoseIt dataset into a TEMU archive
//!
//! `temu import poseit --src DIR --out ARCHIVE` converts PoseIt's on-disk layout
//! (one folder per grasp, `<object>_<unix_ts>_F<force>_pose<idx>`) into the archive
//! layout of [`temu_schemas::archive`], so replay, the dataset builder and training
//! run on it unchanged.
//!
//! ## Mapping
//! - `gelsight/`, `rgb/`, `side_cam/`, `top_cam/`: every `<prefix>_<idx>_<ts>.jpg` is
//!   stored as it is on disk, `ImageEncoding::Jpeg` (the file's bytes, after a decode
//!   that refuses undecodable files), on `tactile`, `rgb`, `side_cam`, `top_cam`; with
//!   `max_width` (`--downscale W`) a wider frame is resized to W wide keeping the aspect
//!   and re-encoded as JPEG at [`DOWNSCALE_JPEG_QUALITY`] (90).
//! - `f_t.csv` (`time,Fx,Fy,Fz,Tx,Ty,Tz`) → `ft`; `gripper.csv` (`timestamp,left,right`)
//!   → `gripper` with `width_m = left + right` (if every value is within ±0.2 they are
//!   taken as finger positions in metres; otherwise the sum is stored in the file's
//!   units and the report says so), `force_n = 0` (PoseIt has no measured grip force)
//!   and `command_force_n` = F of the folder name; `robot.csv` → `joints`, columns
//!   mapped from the header (see [`map_robot_columns`]). `depth/` is counted, not imported.
//! - `stages.csv` → a `PhaseStart` per row (`fin` → `Phase::Done`); `label.csv` →
//!   `PhaseOutcome` (at the start of the next stage) for pass / slip / drop;
//!   `notpresent` or a missing row gives no outcome, an unexpected value a warning
//!   and no outcome. A `GroundTruth` event closes the episode: `unstable` from the
//!   stability outcome, no slip onset, no oracle.
//! - Time: PoseIt's Unix seconds, exactly converted to ns (absolute). **Whole-second
//!   rule:** k samples of one stream sharing the same whole-second stamp s get
//!   s + i/k (i = 0…k−1, ordered by frame index for images, by row order for CSVs).
//!   Each stream is sorted by stamp. A sample earlier than what the stream already
//!   holds (folders overlapping in time) is dropped and reported; event stamps are
//!   clamped instead so an episode stays whole (also reported).
//! - Episodes: one per folder; episode number = the folder's index in the order
//!   (unix_ts, name) over every folder of `src`, so numbers are stable across resumes.
//!
//! ## Parallelism
//! Folders are planned (CSVs parsed, frames listed) in parallel over folders; JPEGs
//! are decoded in parallel in batches of 32 frames of one stream, and everything is
//! written in episode order, so the output is deterministic and memory stays bounded.
//!
//! ## Resume
//! Folders are imported in chunks. Each chunk is written by an [`ArchiveWriter`] into
//! `ARCHIVE/.staging`, finished, and then merged: its segments are renamed into the
//! archive under fresh segment numbers, the manifest is rebuilt from the segments, and
//! `ARCHIVE/import_state.json` (folders done, next seq and last stamp per stream) and
//! `import_report.json` are rewritten. A marker `.staging/MERGING` (the chunk's
//! folders) is written before the first rename, so `--resume` after a crash completes
//! an interrupted merge, or discards an unmerged staging folder and redoes the chunk.
//! The unit of loss is one chunk.

// A skipped folder's report travels as the Err of its plan: rare, not hot.
#![allow(clippy::result_large_err)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use temu_archive::{ArchiveWriter, WriterOptions};
use temu_schemas::archive as layout;
use temu_schemas::episodes::EpisodeRecord;
use temu_schemas::keys::RobotId;
use temu_schemas::{
    EpisodeEvent, EventKind, ForceTorque, GripperState, Header, ImageEncoding, ImageFrame, JointState, Message, Outcome,
    Phase, Stream, MAX_NAME_LEN,
};

pub const STATE_FILE: &str = "import_state.json";
pub const REPORT_FILE: &str = "import_report.json";
const STAGING: &str = ".staging";
const MERGING: &str = "MERGING";

/// What to import and how.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub src: PathBuf,
    pub out: PathBuf,
    pub robot: String,
    pub resume: bool,
    /// Downscale frames wider than this (aspect kept).
    pub max_width: Option<u32>,
    /// Folders per chunk (the unit of resume).
    pub chunk: usize,
}

impl ImportOptions {
    pub fn new(src: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        ImportOptions { src: src.into(), out: out.into(), robot: "poseit".into(), resume: false, max_width: None, chunk: 16 }
    }
}

/// Per-folder result.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct FolderReport {
    pub folder: String,
    /// imported | skipped
    pub status: String,
    pub episode: Option<u64>,
    pub object: Option<String>,
    pub force_level_n: Option<f32>,
    pub pose: Option<u8>,
    /// Why it was skipped.
    pub reason: Option<String>,
    pub warnings: Vec<String>,
    pub notes: Vec<String>,
    pub messages: BTreeMap<String, u64>,
    pub depth_files_ignored: u64,
}

/// `import_report.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ImportReport {
    pub src: String,
    pub out: String,
    pub robot: String,
    pub folders_seen: u64,
    pub imported: u64,
    pub skipped: u64,
    /// Folders skipped by `--resume` because an earlier run imported them.
    pub already_imported: u64,
    pub warnings: u64,
    pub messages: BTreeMap<String, u64>,
    pub notes: Vec<String>,
    pub folders: Vec<FolderReport>,
}

impl ImportReport {
    /// A short human summary.
    pub fn summary(&self) -> String {
        let mut s = format!(
            "PoseIt import {} → {} (robot {}): {} folders, {} imported, {} skipped, {} already imported, {} warnings\n",
            self.src, self.out, self.robot, self.folders_seen, self.imported, self.skipped, self.already_imported, self.warnings
        );
        for (k, v) in &self.messages {
            s += &format!("  {k:<9} {v} messages\n");
        }
        for n in &self.notes {
            s += &format!("  note: {n}\n");
        }
        for f in &self.folders {
            if let Some(r) = &f.reason {
                s += &format!("  {}: skipped: {r}\n", f.folder);
            }
            for w in &f.warnings {
                s += &format!("  {}: warning: {w}\n", f.folder);
            }
        }
        s
    }
}

/// `import_state.json`: what `--resume` needs.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct ImportState {
    robot: String,
    src: String,
    done: BTreeSet<String>,
    next_seq: BTreeMap<String, u64>,
    last_stamp: BTreeMap<String, i64>,
}

// ---------------------------------------------------------------- parsing

/// Exact seconds → ns for decimal strings ("1613780549", "1613780549.0123"); other
/// float syntaxes go through f64.
pub fn parse_time_ns(s: &str) -> Option<i64> {
    let s = s.trim();
    if s.is_empty() {
        return None;
    }
    if s.bytes().all(|b| b.is_ascii_digit() || b == b'.' || b == b'-') && s.bytes().filter(|b| *b == b'.').count() <= 1 {
        let neg = s.starts_with('-');
        let body = s.trim_start_matches('-');
        let (int, frac) = body.split_once('.').unwrap_or((body, ""));
        if int.is_empty() && frac.is_empty() {
            return None;
        }
        let i: i64 = if int.is_empty() { 0 } else { int.parse().ok()? };
        let mut f = frac.chars().take(9).collect::<String>();
        while f.len() < 9 {
            f.push('0');
        }
        let ns = i.checked_mul(1_000_000_000)?.checked_add(f.parse::<i64>().ok()?)?;
        return Some(if neg { -ns } else { ns });
    }
    let v: f64 = s.parse().ok()?;
    (v.is_finite() && v.abs() < 9.0e9).then(|| (v * 1e9).round() as i64)
}

/// Applies the whole-second rule to stamps given in their order key order:
/// each run of k equal whole-second stamps becomes s + i/k.
pub fn spread_whole_seconds(stamps: &mut [i64]) {
    let mut groups: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for (i, s) in stamps.iter().enumerate() {
        if s.rem_euclid(1_000_000_000) == 0 {
            groups.entry(*s).or_default().push(i);
        }
    }
    for (s, idx) in groups {
        let k = idx.len() as i64;
        for (i, at) in idx.into_iter().enumerate() {
            stamps[at] = s + (i as i64) * 1_000_000_000 / k;
        }
    }
}

/// `<object>_<unix_ts>_F<force>_pose<idx>`.
pub fn parse_folder_name(name: &str) -> Option<(String, i64, f32, u8)> {
    let mut parts = name.rsplitn(4, '_');
    let pose = parts.next()?.strip_prefix("pose")?.parse::<u8>().ok()?;
    let force = parts.next()?.strip_prefix('F')?.parse::<f32>().ok().filter(|f| f.is_finite())?;
    let ts = parts.next()?.parse::<i64>().ok()?;
    let object = parts.next()?.to_string();
    (!object.is_empty()).then_some((object, ts, force, pose))
}

fn truncate_name(s: &str) -> String {
    let mut end = s.len().min(MAX_NAME_LEN);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_string()
}

/// A CSV file: header (lower-cased, if the first row is not numeric) and rows.
struct Csv {
    header: Option<Vec<String>>,
    rows: Vec<(usize, Vec<String>)>,
}

/// Header rule per file: `Numeric` files have a header when any first-row field is
/// not a number; `Named` files (stages, labels) when the first field is one of the
/// given header words.
#[derive(Clone, Copy)]
enum HeaderRule {
    Numeric,
    Named(&'static [&'static str]),
}

fn read_csv(path: &Path, rule: HeaderRule) -> std::io::Result<Csv> {
    Ok(parse_csv(&std::fs::read_to_string(path)?, rule))
}

fn parse_csv(text: &str, rule: HeaderRule) -> Csv {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let mut header = None;
    let mut rows = Vec::new();
    if let Some((n, first)) = lines.next() {
        let f: Vec<String> = first.split(',').map(|c| c.trim().to_string()).collect();
        let is_header = match rule {
            HeaderRule::Numeric => f.iter().any(|c| c.parse::<f64>().is_err()),
            HeaderRule::Named(words) => f.first().is_some_and(|c| words.contains(&c.to_ascii_lowercase().as_str())),
        };
        if is_header {
            header = Some(f.iter().map(|c| c.to_ascii_lowercase()).collect());
        } else {
            rows.push((n + 1, f));
        }
    }
    for (n, l) in lines {
        rows.push((n + 1, l.split(',').map(|c| c.trim().to_string()).collect()));
    }
    Csv { header, rows }
}

/// Entry points for the fuzz targets (`fuzz/`): the CSV parsing of one
/// PoseIt file, from its text, as the importer does it. Not an API.
#[doc(hidden)]
pub mod fuzzing {
    use super::*;

    /// Parses `text` as the importer parses `file` (`stages.csv`, `label.csv`,
    /// `robot.csv`, or any numeric file), with `cols` as its numeric columns;
    /// returns the numeric rows and the warnings.
    pub fn csv_file(file: &str, text: &str, cols: &[usize]) -> (usize, Vec<String>) {
        let rule = match file {
            "stages.csv" => HeaderRule::Named(&["stage", "stages", "name", "phase"]),
            "label.csv" => HeaderRule::Named(&["phase", "stage", "name"]),
            _ => HeaderRule::Numeric,
        };
        let csv = parse_csv(text, rule);
        let mut w = Vec::new();
        if let Some(h) = &csv.header {
            let _ = map_robot_columns(h);
        }
        let cols = if cols.is_empty() { &[0][..] } else { cols };
        let rows = numeric_rows(&csv, cols, file, &mut w);
        (rows.len(), w)
    }
}

/// Numeric rows of a CSV with `cols` columns (time first); malformed rows are
/// counted into one warning.
fn numeric_rows(csv: &Csv, cols: &[usize], file: &str, w: &mut Vec<String>) -> Vec<(i64, Vec<f32>)> {
    let mut out = Vec::new();
    let mut bad = Vec::new();
    for (line, r) in &csv.rows {
        let t = cols.first().and_then(|c| r.get(*c)).and_then(|s| parse_time_ns(s));
        let vals: Option<Vec<f32>> =
            cols[1..].iter().map(|c| r.get(*c).and_then(|s| s.parse::<f32>().ok()).filter(|v| v.is_finite())).collect();
        match (t, vals) {
            (Some(t), Some(v)) => out.push((t, v)),
            _ => bad.push(*line),
        }
    }
    if !bad.is_empty() {
        w.push(format!("{file}: {} malformed row(s) skipped (lines {:?}{})", bad.len(), &bad[..bad.len().min(5)], if bad.len() > 5 { ", …" } else { "" }));
    }
    out
}

fn find_col(header: &[String], names: &[&str]) -> Option<usize> {
    header.iter().position(|h| names.iter().any(|n| h == n))
}

/// Maps robot.csv's header: a time column (`time`/`stamp`), position columns
/// (names containing `pos`) and velocity columns (`vel`), each ordered by the joint
/// index in the name when every such column has one, else by column order; the first
/// 6 of each are used. Returns (time, positions, velocities, unmapped column names).
pub fn map_robot_columns(header: &[String]) -> (Option<usize>, Vec<usize>, Vec<usize>, Vec<String>) {
    let time = header.iter().position(|h| h.contains("time") || h.contains("stamp"));
    let digits = |h: &str| -> Option<u32> {
        let d: String = h.chars().filter(|c| c.is_ascii_digit()).collect();
        d.parse().ok()
    };
    let pick = |key: &str| -> Vec<usize> {
        let mut v: Vec<usize> =
            (0..header.len()).filter(|i| Some(*i) != time && header[*i].contains(key)).collect();
        if v.iter().all(|i| digits(&header[*i]).is_some()) {
            v.sort_by_key(|i| digits(&header[*i]));
        }
        v
    };
    let pos = pick("pos");
    let vel: Vec<usize> = pick("vel").into_iter().filter(|i| !pos.contains(i)).collect();
    let used: BTreeSet<usize> = time.into_iter().chain(pos.iter().take(6).copied()).chain(vel.iter().take(6).copied()).collect();
    let unmapped = (0..header.len()).filter(|i| !used.contains(i)).map(|i| header[i].clone()).collect();
    (time, pos.into_iter().take(6).collect(), vel.into_iter().take(6).collect(), unmapped)
}

fn stage_phase(name: &str) -> Option<Phase> {
    Some(match name.to_ascii_lowercase().as_str() {
        "grasp" | "grasping" => Phase::Grasping,
        "pose" => Phase::Pose,
        "stability" => Phase::Stability,
        "retract" => Phase::Retract,
        "release" => Phase::Release,
        "fin" | "done" => Phase::Done,
        _ => return None,
    })
}

// ---------------------------------------------------------------- planning

struct FramePlan {
    path: PathBuf,
    stamp: i64,
}

/// Everything of a folder except decoded frames.
struct Plan {
    name: String,
    sort_ts: i64,
    report: FolderReport,
    object: String,
    force: f32,
    pose: u8,
    events: Vec<(i64, EventKind)>,
    ft: Vec<(i64, [f32; 6])>,
    gripper: Vec<(i64, f32)>,
    joints: Vec<(i64, [f32; 12])>,
    frames: Vec<(Stream, Vec<FramePlan>)>,
}

const IMAGE_DIRS: [(&str, Stream); 4] =
    [("gelsight", Stream::Tactile), ("rgb", Stream::Rgb), ("side_cam", Stream::SideCam), ("top_cam", Stream::TopCam)];

fn list_frames(dir: &Path, w: &mut Vec<String>, label: &str) -> Option<Vec<FramePlan>> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(_) => {
            w.push(format!("{label}/: missing, stream not imported"));
            return None;
        }
    };
    let mut items: Vec<(i64, u64, PathBuf)> = Vec::new();
    let mut bad = 0;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let lower = name.to_ascii_lowercase();
        let Some(stem) = lower.strip_suffix(".jpg").or_else(|| lower.strip_suffix(".jpeg")) else { continue };
        let mut p = stem.rsplitn(3, '_');
        let parsed = (|| {
            let ts = parse_time_ns(p.next()?)?;
            let idx = p.next()?.parse::<u64>().ok()?;
            p.next()?;
            Some((ts, idx))
        })();
        match parsed {
            Some((ts, idx)) => items.push((ts, idx, e.path())),
            None => bad += 1,
        }
    }
    if bad > 0 {
        w.push(format!("{label}/: {bad} file(s) not named <prefix>_<idx>_<ts>.jpg skipped"));
    }
    if items.is_empty() {
        w.push(format!("{label}/: no frames"));
    }
    items.sort_by_key(|a| (a.1, a.0));
    let mut stamps: Vec<i64> = items.iter().map(|i| i.0).collect();
    spread_whole_seconds(&mut stamps);
    let mut frames: Vec<FramePlan> =
        items.into_iter().zip(stamps).map(|((_, _, path), stamp)| FramePlan { path, stamp }).collect();
    frames.sort_by_key(|f| f.stamp);
    Some(frames)
}

fn spread_rows<T>(rows: &mut [(i64, T)]) {
    let mut stamps: Vec<i64> = rows.iter().map(|r| r.0).collect();
    spread_whole_seconds(&mut stamps);
    for (r, s) in rows.iter_mut().zip(stamps) {
        r.0 = s;
    }
    rows.sort_by_key(|r| r.0);
}

fn load_csv(dir: &Path, file: &str, w: &mut Vec<String>) -> Option<Csv> {
    let rule = match file {
        "stages.csv" => HeaderRule::Named(&["stage", "stages", "name", "phase"]),
        "label.csv" => HeaderRule::Named(&["phase", "stage", "name"]),
        _ => HeaderRule::Numeric,
    };
    match read_csv(&dir.join(file), rule) {
        Ok(c) if c.rows.is_empty() => {
            w.push(format!("{file}: empty"));
            None
        }
        Ok(c) => Some(c),
        Err(e) => {
            w.push(format!("{file}: {}", if e.kind() == std::io::ErrorKind::NotFound { "missing".into() } else { e.to_string() }));
            None
        }
    }
}

fn plan_folder(dir: &Path) -> std::result::Result<Plan, FolderReport> {
    let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let mut r = FolderReport { folder: name.clone(), ..Default::default() };
    let mut w = Vec::new();
    let parsed = parse_folder_name(&name);
    let (object, ts, force, pose) = match parsed {
        Some((o, t, f, p)) => (o, Some(t), f, p),
        None => {
            w.push("folder name is not <object>_<unix_ts>_F<force>_pose<idx>: object = folder name, force 0, pose 255 (unknown)".into());
            (name.clone(), None, 0.0, 255)
        }
    };
    let object = truncate_name(&object);
    // stages
    let Some(stages) = load_csv(dir, "stages.csv", &mut w) else {
        r.status = "skipped".into();
        r.reason = Some("no usable stages.csv: no phase times, cannot form an episode".into());
        r.warnings = w;
        return Err(r);
    };
    let mut events: Vec<(i64, EventKind)> = Vec::new();
    let mut starts: BTreeMap<Phase, i64> = BTreeMap::new();
    for (line, row) in &stages.rows {
        let (Some(n), Some(t)) = (row.first(), row.get(1).and_then(|t| parse_time_ns(t))) else {
            w.push(format!("stages.csv line {line}: malformed row skipped"));
            continue;
        };
        match stage_phase(n) {
            Some(p) => {
                starts.insert(p, t);
                events.push((t, EventKind::PhaseStart { phase: p }));
            }
            None => w.push(format!("stages.csv line {line}: unknown stage `{n}` skipped")),
        }
    }
    if events.is_empty() {
        r.status = "skipped".into();
        r.reason = Some("stages.csv has no valid stage row".into());
        r.warnings = w;
        return Err(r);
    }
    events.sort_by_key(|e| e.0);
    let end = events.iter().map(|e| e.0).max().unwrap_or(0);
    // labels
    let mut outcomes: BTreeMap<Phase, Outcome> = BTreeMap::new();
    if let Some(labels) = load_csv(dir, "label.csv", &mut w) {
        for (line, row) in &labels.rows {
            let (Some(ph), Some(res)) = (row.first(), row.get(1)) else {
                w.push(format!("label.csv line {line}: malformed row skipped"));
                continue;
            };
            let phase = match ph.to_ascii_lowercase().as_str() {
                "grasp" | "grasping" => Phase::Grasping,
                "pose" => Phase::Pose,
                "stability" => Phase::Stability,
                "retract" => Phase::Retract,
                other => {
                    w.push(format!("label.csv line {line}: unknown phase `{other}` skipped"));
                    continue;
                }
            };
            match res.to_ascii_lowercase().as_str() {
                "notpresent" => r.notes.push(format!("{} label notpresent: no outcome", phase.name())),
                v => match Outcome::from_name(v) {
                    Some(o) => {
                        outcomes.insert(phase, o);
                    }
                    None => w.push(format!("label.csv line {line}: unexpected {} value `{v}`: no outcome", phase.name())),
                },
            }
        }
    }
    for (phase, o) in &outcomes {
        let Some(start) = starts.get(phase) else {
            w.push(format!("label for {} but no such stage: outcome at episode end", phase.name()));
            events.push((end, EventKind::PhaseOutcome { phase: *phase, outcome: *o }));
            continue;
        };
        let next = starts.values().filter(|t| **t > *start).min().copied().unwrap_or(end.max(*start));
        events.push((next, EventKind::PhaseOutcome { phase: *phase, outcome: *o }));
    }
    let unstable = outcomes.get(&Phase::Stability).map(|o| o.is_unstable());
    events.push((end, EventKind::GroundTruth { unstable, slip_onset_ns: None, oracle_p_unstable: None, observable_oracle_p_unstable: None }));
    events.sort_by_key(|e| e.0);
    // f/t
    let mut ft = Vec::new();
    if let Some(c) = load_csv(dir, "f_t.csv", &mut w) {
        let cols: Vec<usize> = match &c.header {
            Some(h) => {
                let want = [["time", "timestamp"], ["fx", "fx"], ["fy", "fy"], ["fz", "fz"], ["tx", "tx"], ["ty", "ty"], ["tz", "tz"]];
                let found: Vec<Option<usize>> = want.iter().map(|n| find_col(h, n)).collect();
                if found.iter().all(|f| f.is_some()) {
                    found.into_iter().flatten().collect()
                } else {
                    w.push(format!("f_t.csv: header {h:?} lacks time,Fx..Tz: columns taken in order"));
                    (0..7).collect()
                }
            }
            None => (0..7).collect(),
        };
        ft = numeric_rows(&c, &cols, "f_t.csv", &mut w)
            .into_iter()
            .map(|(t, v)| (t, [v[0], v[1], v[2], v[3], v[4], v[5]]))
            .collect();
        spread_rows(&mut ft);
    }
    // gripper
    let mut gripper = Vec::new();
    if let Some(c) = load_csv(dir, "gripper.csv", &mut w) {
        let cols = match &c.header {
            Some(h) => match (find_col(h, &["timestamp", "time"]), find_col(h, &["left"]), find_col(h, &["right"])) {
                (Some(a), Some(b), Some(d)) => vec![a, b, d],
                _ => {
                    w.push(format!("gripper.csv: header {h:?} lacks timestamp,left,right: columns taken in order"));
                    vec![0, 1, 2]
                }
            },
            None => vec![0, 1, 2],
        };
        let rows = numeric_rows(&c, &cols, "gripper.csv", &mut w);
        let metres = rows.iter().all(|(_, v)| v[0].abs() <= 0.2 && v[1].abs() <= 0.2);
        if !metres && !rows.is_empty() {
            r.notes.push("gripper left/right exceed 0.2: not finger positions in metres; width_m = left + right in the file's units".into());
        }
        gripper = rows.into_iter().map(|(t, v)| (t, v[0] + v[1])).collect();
        spread_rows(&mut gripper);
    }
    // joints
    let mut joints = Vec::new();
    if let Some(c) = load_csv(dir, "robot.csv", &mut w) {
        let (cols, npos, nvel) = match &c.header {
            Some(h) => {
                let (t, pos, vel, unmapped) = map_robot_columns(h);
                if !unmapped.is_empty() {
                    r.notes.push(format!("robot.csv: columns not mapped: {unmapped:?}"));
                }
                if pos.len() < 6 || vel.len() < 6 {
                    w.push(format!("robot.csv: {} position and {} velocity columns found (6 each expected); missing ones are 0", pos.len(), vel.len()));
                }
                match t {
                    Some(t) => {
                        let (np, nv) = (pos.len(), vel.len());
                        (std::iter::once(t).chain(pos).chain(vel).collect::<Vec<_>>(), np, nv)
                    }
                    None => {
                        w.push("robot.csv: no time column: joints not imported".into());
                        (vec![], 0, 0)
                    }
                }
            }
            None => {
                r.notes.push("robot.csv has no header: assumed time, 6 positions, 6 velocities".into());
                ((0..13).collect(), 6, 6)
            }
        };
        if !cols.is_empty() {
            for (t, v) in numeric_rows(&c, &cols, "robot.csv", &mut w) {
                let mut j = [0f32; 12];
                j[..npos].copy_from_slice(&v[..npos]);
                j[6..6 + nvel].copy_from_slice(&v[npos..npos + nvel]);
                joints.push((t, j));
            }
            spread_rows(&mut joints);
        }
    }
    // images
    let mut frames = Vec::new();
    for (d, s) in IMAGE_DIRS {
        if let Some(f) = list_frames(&dir.join(d), &mut w, d) {
            frames.push((s, f));
        }
    }
    r.depth_files_ignored = std::fs::read_dir(dir.join("depth"))
        .map(|rd| rd.flatten().filter(|e| e.path().extension().is_some_and(|x| x == "tif" || x == "tiff")).count() as u64)
        .unwrap_or(0);
    r.warnings = w;
    r.object = Some(object.clone());
    r.force_level_n = Some(force);
    r.pose = Some(pose);
    let sort_ts = ts.unwrap_or(events[0].0.div_euclid(1_000_000_000));
    Ok(Plan { name, sort_ts, report: r, object, force, pose, events, ft, gripper, joints, frames })
}

// ---------------------------------------------------------------- writing

/// JPEG quality of the frames `--downscale` re-encodes.
pub const DOWNSCALE_JPEG_QUALITY: u8 = 90;

/// A frame file as it goes into the archive: the file's own JPEG bytes, or,
/// when it is wider than `max_width`, resized (triangle filter, aspect kept)
/// and re-encoded at [`DOWNSCALE_JPEG_QUALITY`]. The file is decoded either
/// way, so an undecodable one is refused here rather than in every window.
fn decode(path: &Path, max_width: Option<u32>) -> std::result::Result<(u32, u32, Vec<u8>), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg).map_err(|e| e.to_string())?;
    match max_width {
        Some(mw) if mw > 0 && img.width() > mw => {
            let rgb = img.to_rgb8();
            let h = ((rgb.height() as u64 * mw as u64 + rgb.width() as u64 / 2) / rgb.width() as u64).max(1) as u32;
            let small = image::imageops::resize(&rgb, mw, h, image::imageops::FilterType::Triangle);
            let (width, height) = small.dimensions();
            let raw = ImageFrame { header: Header::default(), width, height, encoding: ImageEncoding::Rgb8, data: small.into_raw() };
            // The encoder `temu ingest --jpeg-quality` uses.
            let jpeg = temu_window::image::encode_jpeg(&raw, DOWNSCALE_JPEG_QUALITY).map_err(|e| e.to_string())?;
            Ok((width, height, jpeg.data))
        }
        _ => Ok((img.width(), img.height(), bytes)),
    }
}

struct Sink<'a> {
    writer: &'a mut ArchiveWriter,
    robot: &'a RobotId,
    state: &'a mut ImportState,
}

impl Sink<'_> {
    /// Writes a message, assigning seq; `None` if dropped (earlier than the stream holds).
    fn put(&mut self, mut msg: Message, clamp: bool) -> Result<bool> {
        let name = msg.stream().name().to_string();
        let last = self.state.last_stamp.get(&name).copied().unwrap_or(i64::MIN);
        let h = msg.header_mut();
        if h.stamp_ns < last {
            if !clamp {
                return Ok(false);
            }
            h.stamp_ns = last;
        }
        let seq = self.state.next_seq.entry(name.clone()).or_insert(0);
        h.seq = *seq;
        *seq += 1;
        self.state.last_stamp.insert(name, h.stamp_ns);
        self.writer.write(self.robot, msg)?;
        Ok(true)
    }
}

fn write_folder(p: Plan, episode: u64, sink: &mut Sink, max_width: Option<u32>) -> Result<(FolderReport, EpisodeRecord)> {
    let mut r = p.report;
    r.status = "imported".into();
    r.episode = Some(episode);
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut dropped: BTreeMap<String, u64> = BTreeMap::new();
    let mut note = |ok: bool, s: Stream, counts: &mut BTreeMap<String, u64>| {
        *(if ok { counts.entry(s.name().into()) } else { dropped.entry(s.name().into()) }).or_default() += 1;
    };
    let header = |t: i64| Header { stamp_ns: t, seq: 0 };
    let mut events = Vec::new();
    let mut clamped = 0;
    for (t, kind) in &p.events {
        let before = sink.state.last_stamp.get("events").copied().unwrap_or(i64::MIN);
        clamped += u64::from(*t < before);
        let ev = EpisodeEvent {
            header: header((*t).max(before)),
            episode,
            object: p.object.clone(),
            force_level_n: p.force,
            pose: p.pose,
            kind: *kind,
        };
        events.push(ev.clone());
        sink.put(Message::Event(ev), true)?;
        *counts.entry("events".into()).or_default() += 1;
    }
    if clamped > 0 {
        r.warnings.push(format!("{clamped} event(s) earlier than the previous episode's: clamped (folders overlap in time)"));
    }
    for (t, v) in &p.ft {
        let ok = sink.put(Message::ForceTorque(ForceTorque { header: header(*t), force: [v[0], v[1], v[2]], torque: [v[3], v[4], v[5]] }), false)?;
        note(ok, Stream::ForceTorque, &mut counts);
    }
    for (t, wdt) in &p.gripper {
        let ok = sink.put(Message::Gripper(GripperState { header: header(*t), width_m: *wdt, force_n: 0.0, command_force_n: p.force }), false)?;
        note(ok, Stream::Gripper, &mut counts);
    }
    for (t, j) in &p.joints {
        let mut position = [0f32; 6];
        let mut velocity = [0f32; 6];
        position.copy_from_slice(&j[..6]);
        velocity.copy_from_slice(&j[6..]);
        let ok = sink.put(Message::Joints(JointState { header: header(*t), position, velocity }), false)?;
        note(ok, Stream::Joints, &mut counts);
    }
    let mut bad = Vec::new();
    for (stream, frames) in &p.frames {
        for chunk in frames.chunks(32) {
            let decoded: Vec<_> = chunk.par_iter().map(|f| (f.stamp, decode(&f.path, max_width), &f.path)).collect();
            for (stamp, d, path) in decoded {
                match d {
                    Ok((width, height, data)) => {
                        let frame = ImageFrame { header: header(stamp), width, height, encoding: ImageEncoding::Jpeg, data };
                        let ok = sink.put(Message::image(*stream, frame).expect("image stream"), false)?;
                        note(ok, *stream, &mut counts);
                    }
                    Err(e) => bad.push(format!("{}: undecodable JPEG skipped: {e}", path.file_name().unwrap_or_default().to_string_lossy())),
                }
            }
        }
    }
    if bad.len() > 5 {
        let n = bad.len();
        bad.truncate(5);
        bad.push(format!("… {} more undecodable JPEGs", n - 5));
    }
    r.warnings.extend(bad);
    for (s, n) in dropped {
        r.warnings.push(format!("{s}: {n} sample(s) earlier than the stream already holds dropped (folders overlap in time)"));
    }
    r.messages = counts;
    let rec = EpisodeRecord::from_events(&events).map_err(|e| anyhow::anyhow!("{}: {e}", r.folder))?;
    Ok((r, rec))
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<()> {
    let tmp = path.with_extension("json.inprogress");
    std::fs::write(&tmp, serde_json::to_vec_pretty(v)?).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn files_under(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let e = e?;
        if e.file_type()?.is_dir() {
            files_under(&e.path(), out)?;
        } else {
            out.push(e.path());
        }
    }
    Ok(())
}

/// Moves every final segment of the staging archive into the archive under a fresh
/// segment number. Idempotent after a crash; the caller removes the staging folder
/// once the state recording the chunk is written.
fn merge_staging(out: &Path, staging: &Path) -> Result<()> {
    let mut files = Vec::new();
    files_under(staging, &mut files)?;
    files.sort();
    for f in files {
        let name = f.file_name().unwrap_or_default().to_string_lossy().to_string();
        if layout::parse_segment_name(&name).is_none() {
            continue;
        }
        let rel = f.parent().expect("under staging").strip_prefix(staging)?.to_path_buf();
        let dir = out.join(&rel);
        std::fs::create_dir_all(&dir)?;
        let index = temu_archive::next_free_index(&dir)?;
        let target = dir.join(layout::segment_name(index));
        // An atomic move: after a crash the file is either still staged or merged.
        std::fs::rename(&f, &target).with_context(|| format!("publishing {}", target.display()))?;
    }
    Ok(())
}

/// Imports `opts.src` into `opts.out`. `progress(done, total)` is called per folder.
pub fn import(opts: &ImportOptions, progress: impl Fn(u64, u64) + Sync) -> Result<ImportReport> {
    let robot = RobotId::new(opts.robot.clone()).map_err(|e| anyhow::anyhow!("--robot: {e}"))?;
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&opts.src)
        .with_context(|| format!("reading {}", opts.src.display()))?
        .flatten()
        .filter(|e| e.file_type().map(|t| t.is_dir()).unwrap_or(false))
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| e.path())
        .collect();
    dirs.sort();
    let staging = opts.out.join(STAGING);
    let state_path = opts.out.join(STATE_FILE);
    let report_path = opts.out.join(REPORT_FILE);
    let (mut state, mut report) = if opts.resume {
        let state: ImportState = serde_json::from_slice(
            &std::fs::read(&state_path).with_context(|| format!("--resume: reading {}", state_path.display()))?,
        )
        .with_context(|| format!("{}", state_path.display()))?;
        if state.robot != opts.robot {
            bail!("--resume: the archive was imported for robot `{}`, not `{}`", state.robot, opts.robot);
        }
        let report: ImportReport = std::fs::read(&report_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        // An interrupted chunk: finish its merge, or discard an unmerged one.
        if staging.exists() {
            let marker = staging.join(MERGING);
            if let Ok(b) = std::fs::read(&marker) {
                let pending: (ImportState, Vec<FolderReport>) = serde_json::from_slice(&b)?;
                merge_staging(&opts.out, &staging)?;
                let mut report = report;
                report.folders.retain(|f| !pending.1.iter().any(|r| r.folder == f.folder));
                report.folders.extend(pending.1);
                temu_archive::repair::refresh_manifest(&opts.out, serde_json::Value::Null)?;
                write_json(&report_path, &report)?;
                write_json(&state_path, &pending.0)?;
                std::fs::remove_dir_all(&staging)?;
                (pending.0, report)
            } else {
                std::fs::remove_dir_all(&staging)?;
                (state, report)
            }
        } else {
            (state, report)
        }
    } else {
        if opts.out.exists() && std::fs::read_dir(&opts.out)?.next().is_some() {
            bail!("{}: exists and is not empty (use --resume to continue an import; nothing was overwritten)", opts.out.display());
        }
        std::fs::create_dir_all(&opts.out)?;
        let state = ImportState { robot: opts.robot.clone(), src: opts.src.display().to_string(), ..Default::default() };
        // Written first, so `--resume` works even if the first chunk never finishes.
        write_json(&state_path, &state)?;
        (state, ImportReport::default())
    };
    report.src = opts.src.display().to_string();
    report.out = opts.out.display().to_string();
    report.robot = opts.robot.clone();
    report.folders_seen = dirs.len() as u64;
    report.already_imported = 0;

    // Plan every folder (CSV parsing, frame listing) in parallel.
    let total = dirs.len() as u64;
    let planned: Vec<std::result::Result<Plan, FolderReport>> = dirs.par_iter().map(|d| plan_folder(d)).collect();
    // Episode number = index of the folder in (unix_ts, name) order over every folder
    // (a folder whose name has no ts sorts by its first stage time, or last).
    let mut keyed: Vec<(i64, String, std::result::Result<Plan, FolderReport>)> = planned
        .into_iter()
        .map(|p| match p {
            Ok(p) => (p.sort_ts, p.name.clone(), Ok(p)),
            Err(r) => (parse_folder_name(&r.folder).map(|x| x.1).unwrap_or(i64::MAX), r.folder.clone(), Err(r)),
        })
        .collect();
    keyed.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
    let mut ok: Vec<(u64, Plan)> = Vec::new();
    for (i, (_, _, p)) in keyed.into_iter().enumerate() {
        match p {
            Ok(p) => ok.push((i as u64, p)),
            Err(r) => {
                report.folders.retain(|f| f.folder != r.folder);
                report.folders.push(r);
            }
        }
    }
    let mut done = 0u64;
    let todo: Vec<(u64, Plan)> = ok
        .into_iter()
        .filter_map(|(i, p)| {
            if state.done.contains(&p.name) {
                done += 1;
                None
            } else {
                Some((i, p))
            }
        })
        .collect();
    report.already_imported = done;
    progress(done + (total - done - todo.len() as u64), total);
    let skipped_now = total - done - todo.len() as u64;
    let mut finished = done + skipped_now;
    let source = serde_json::json!({"kind": "poseit", "src": opts.src.display().to_string(), "robot": opts.robot, "max_width": opts.max_width});
    let mut iter = todo.into_iter().peekable();
    while iter.peek().is_some() {
        let chunk: Vec<(u64, Plan)> = iter.by_ref().take(opts.chunk.max(1)).collect();
        if staging.exists() {
            std::fs::remove_dir_all(&staging)?;
        }
        let mut writer = ArchiveWriter::create(&staging, WriterOptions::default(), source.clone())?;
        let mut new_state = state.clone();
        let mut reports = Vec::new();
        for (episode, plan) in chunk {
            let name = plan.name.clone();
            let (r, rec) = {
                let mut sink = Sink { writer: &mut writer, robot: &robot, state: &mut new_state };
                write_folder(plan, episode, &mut sink, opts.max_width)?
            };
            writer.add_episode(&robot, rec);
            new_state.done.insert(name);
            reports.push(r);
            finished += 1;
            progress(finished, total);
        }
        writer.finish()?;
        write_json(&staging.join(MERGING), &(&new_state, &reports))?;
        merge_staging(&opts.out, &staging)?;
        if !opts.out.join(layout::MANIFEST_FILE).exists() {
            temu_archive::write_manifest(&opts.out, &layout::Manifest::new(format!("temu {}", env!("CARGO_PKG_VERSION")), source.clone()))?;
        }
        temu_archive::repair::refresh_manifest(&opts.out, source.clone())?;
        report.folders.retain(|f| !reports.iter().any(|r| r.folder == f.folder));
        report.folders.extend(reports);
        finalize(&mut report);
        write_json(&report_path, &report)?;
        write_json(&state_path, &new_state)?;
        std::fs::remove_dir_all(&staging)?;
        state = new_state;
    }
    if !opts.out.join(layout::MANIFEST_FILE).exists() {
        temu_archive::repair::refresh_manifest(&opts.out, source)?;
    }
    finalize(&mut report);
    write_json(&report_path, &report)?;
    write_json(&state_path, &state)?;
    Ok(report)
}

fn finalize(report: &mut ImportReport) {
    report.folders.sort_by(|a, b| (a.episode.unwrap_or(u64::MAX), &a.folder).cmp(&(b.episode.unwrap_or(u64::MAX), &b.folder)));
    report.imported = report.folders.iter().filter(|f| f.status == "imported").count() as u64;
    report.skipped = report.folders.iter().filter(|f| f.status == "skipped").count() as u64;
    report.warnings = report.folders.iter().map(|f| f.warnings.len() as u64).sum();
    report.messages.clear();
    for f in &report.folders {
        for (k, v) in &f.messages {
            *report.messages.entry(k.clone()).or_default() += v;
        }
    }
    report.notes = vec![
        "gripper force_n is 0: PoseIt has no measured grip force".into(),
        "depth/*.tif frames are not imported (counted per folder as depth_files_ignored)".into(),
        "whole-second rule: k samples of a stream sharing whole second s get s + i/k, by frame index / row order".into(),
    ];
}

/// The `temu import poseit` command line.
pub mod cli {
    use std::path::PathBuf;

    use anyhow::Result;
    use clap::{Args, Subcommand};
    use indicatif::{ProgressBar, ProgressStyle};

    #[derive(Subcommand, Debug)]
    pub enum ImportCommand {
        /// Convert the real PoseIt dataset (one folder per grasp) into an archive.
        Poseit(PoseitArgs),
    }

    #[derive(Args, Debug)]
    pub struct PoseitArgs {
        /// PoseIt root: one folder per grasp, `<object>_<unix_ts>_F<force>_pose<idx>`.
        #[arg(long)]
        pub src: PathBuf,
        /// Output archive; must not exist or be empty unless --resume.
        #[arg(long)]
        pub out: PathBuf,
        /// Robot id all episodes are written under.
        #[arg(long, default_value = "poseit")]
        pub robot: String,
        /// Continue an earlier import into --out, skipping folders it completed.
        #[arg(long)]
        pub resume: bool,
        /// Downscale frames wider than W pixels to W (aspect kept).
        #[arg(long, alias = "max-width", value_name = "W")]
        pub downscale: Option<u32>,
        /// Folders per chunk (the unit of resume).
        #[arg(long, default_value_t = 16)]
        pub chunk: usize,
    }

    pub fn main(cmd: ImportCommand) -> Result<()> {
        let ImportCommand::Poseit(a) = cmd;
        let opts = crate::ImportOptions {
            src: a.src,
            out: a.out,
            robot: a.robot,
            resume: a.resume,
            max_width: a.downscale,
            chunk: a.chunk,
        };
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template("{bar:40} {pos}/{len} folders {elapsed_precise} (eta {eta})")
                .expect("valid template"),
        );
        let report = crate::import(&opts, |done, total| {
            bar.set_length(total);
            bar.set_position(done);
        })?;
        bar.finish_and_clear();
        print!("{}", report.summary());
        println!("report: {}", opts.out.join(crate::REPORT_FILE).display());
        Ok(())
    }
}
