//! # temu-dataset: archive → training windows
//!
//! `temu dataset build --archive A --spec S --out D` turns an archive into
//! the seeds' task: per episode, the window that **ends where the stability
//! phase starts**, labelled with the stability outcome (pass = 0, slip/drop =
//! 1). Episodes that lost the object before the shake carry no stability label
//! and are excluded, as in the seeds. With `--sliding`, windows on the
//! streaming hop grid over each whole episode are added (for streaming
//! training), labelled with the episode's label and their time to the slip
//! onset.
//!
//! Windows come from [`temu_window::Assembler`] fed with each robot's streams
//! in time order — the very code the live windowing service runs — and a
//! window is taken once the assembler is ready for its end time, as live. So
//! the same archive gives the same windows bit for bit offline and through
//! replay → windowing service: training/serving skew has nowhere to hide.
//!
//! Normalisation: if the spec has none, per-channel mean and standard
//! deviation of `ft` and `proprio` over the unmasked timesteps of the
//! *training* decision windows of the random split go into the output spec
//! (`D/spec.json`). The frames layout stores raw values and also writes, for
//! each split rule, the spec whose statistics come from *that* rule's
//! training windows (`D/specs/<rule>.json`, ids in `dataset.json`'s
//! `split_specs`): a model trained on the leave-objects-out split takes its
//! statistics from its own training part, never from the test objects (the
//! loader's `Dataset.for_split`). The rows layout stores standardised values:
//! a first pass computes the random split's statistics and the windows are
//! built with them.
//!
//! ## Parallel, in chunks
//!
//! Each robot's episodes are cut into chunks (at most [`CHUNKS_PER_ROBOT`],
//! of at least [`CHUNK_EPISODES`]); worker threads build chunks, each from its
//! own slice of the archive ([`MergedReader::between`]: the row groups that can
//! hold the chunk's windows and their reference history), and the results are
//! written in chunk order, so the output does not depend on the thread count.
//! Normalisation statistics are summed in the one sequential order (robots,
//! then training decision windows by end), so they are the same bits as a
//! single pass's.
//!
//! ## Output (readable with pyarrow alone; README "The dataset builder")
//!
//! ```text
//! D/spec.json                          the window spec the windows were built with (embed it in the model)
//! D/specs/<rule>.json                  (frames layout) the spec with <rule>'s training statistics
//! D/dataset.json                       source archive, seed, counts, split membership, input shapes, layout
//! D/windows/part-000000.parquet        one row per window
//! D/frames/<input>/part-<chunk>.parquet   (frames layout) each prepared frame once
//! ```
//!
//! Columns: `robot` utf8, `episode` uint64, `end_ns` int64, `kind` utf8
//! (`decision` | `sliding`), `label` uint8 (1 = unstable), `object` utf8,
//! `pose` uint8, `force_level_n` float32, `slip_onset_ns` int64 (null),
//! `time_to_onset_ns` int64 (null: `slip_onset_ns - end_ns`), `phase` utf8
//! (the phase the episode is in at the window's last nanosecond, `none`
//! before the first), `oracle_p_unstable` and `observable_oracle_p_unstable`
//! float32 (null: the simulator's two oracles), with `--slip-state` `slipping` bool (null: whether
//! the object slips in the hand at the window's last nanosecond, from the
//! episode's slip intervals; null when the archive does not report them),
//! `since_slip_ns` int64 (null: 0 while slipping, else how long before the
//! last nanosecond the latest slip ended; null also before the first slip),
//! `split_random`, `split_objects`, `split_poses` utf8 (`train` | `val` |
//! `test`), `reference_found` bool, `dropped_non_finite` uint32, and per input:
//!
//! - [`Layout::Frames`] (dataset version 2, the default): image inputs as
//!   `<name>_frames` `fixed_size_list<int64>[T·F]` (rows of `frames/<name>/`,
//!   −1 where masked) and `<name>_reference` int64 (−1: none); `ft` and
//!   `proprio` as `fixed_size_list<float32>` of **raw** values (standardise
//!   with `spec.json` at present timesteps); frames tables `robot`,
//!   `stamp_ns`, `pixels` `fixed_size_binary[3·H·W]` (planar u8).
//! - [`Layout::Rows`] (version 1): `<name>` `fixed_size_list<float32>`
//!   `[prod(shape)]` — the model's values, standardised (row-major, shape in
//!   `dataset.json` and the field metadata `temu.shape`).
//!
//! Both with `<name>_mask` `fixed_size_list<uint8>[T]`. `temu_models.data.load`
//! reads both layouts to the same arrays, bit for bit.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use arrow::array::{
    ArrayRef, BooleanBuilder, FixedSizeListBuilder, Float32Builder, Int64Builder, RecordBatch, StringBuilder, UInt32Builder,
    UInt64Builder, UInt8Builder,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use serde::Serialize;
use temu_archive::{Archive, MergedReader};
use temu_schemas::episodes::{EpisodeRecord, TIMED_PHASES};
use temu_schemas::keys::RobotId;
use temu_schemas::window::{Ends, Normalization, Window, WindowSpec, FT_DIM, FT_INPUT, PROPRIO_DIM, PROPRIO_INPUT};
use temu_schemas::{Phase, Stream};
use temu_sim::rng::Rng;
use temu_window::{Assembler, FrameEnds, WindowRefs};

/// What to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub archive: PathBuf,
    pub spec: WindowSpec,
    pub out: PathBuf,
    /// Seed of the split assignments.
    pub seed: u64,
    /// Add sliding windows on the hop grid over whole episodes (at the
    /// frames, for a spec with frame ends).
    pub sliding: bool,
    /// Keep one sliding window in `stride` (per robot, in end order; 1: all).
    pub stride: u32,
    /// With a stride: keep every sliding window whose last instant lies
    /// within this many ns of its episode's ground-truth slip onset (before
    /// or after), so a training set thinned away from the onsets keeps every
    /// frame around them. 0: none.
    pub dense_near_onset_ns: i64,
    /// Add the columns `slipping` and `since_slip_ns` (the archive's slip
    /// ground truth at each window's end; the slip-onset task's labels). Off
    /// by default: a dataset without them is written as the builds before
    /// they existed wrote it.
    pub slip_state: bool,
    /// How the windows are stored.
    pub layout: Layout,
    /// Worker threads (0: one per core). The output does not depend on it.
    pub threads: usize,
    /// Episodes per unit of parallel work (0: [`CHUNK_EPISODES`]). The
    /// windows do not depend on it; the frames layout stores a frame once per
    /// chunk that uses it, so its bytes do.
    pub chunk_episodes: usize,
}

impl BuildOptions {
    /// The defaults: decision windows only, seed 0, the frames layout, every core.
    pub fn new(archive: impl Into<PathBuf>, spec: WindowSpec, out: impl Into<PathBuf>) -> BuildOptions {
        BuildOptions {
            archive: archive.into(),
            spec,
            out: out.into(),
            seed: 0,
            sliding: false,
            stride: 1,
            dense_near_onset_ns: 0,
            slip_state: false,
            layout: Layout::Frames,
            threads: 0,
            chunk_episodes: 0,
        }
    }
}

/// What was built.
#[derive(Debug, Clone, Default, Serialize)]
pub struct BuildSummary {
    pub windows: u64,
    pub decision_windows: u64,
    pub sliding_windows: u64,
    pub episodes_labelled: u64,
    /// Episodes without a stability label (object lost before the shake).
    pub episodes_excluded: u64,
    pub unstable: u64,
    pub spec_id: String,
}

/// A window to take: where it ends and what it is.
#[derive(Debug, Clone)]
struct Anchor {
    end_ns: i64,
    episode: usize,
    decision: bool,
}

/// Train/val/test of one episode under the three split rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Splits {
    random: Split,
    objects: Split,
    poses: Split,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// Groups (objects or poses) held out: sorted, shuffled with the seed, the
/// first 15 % (at least one) to test, the next 15 % to val, the rest train.
fn hold_out<T: Ord + Clone>(items: &BTreeSet<T>, seed: u64, salt: u64) -> BTreeMap<T, Split> {
    let mut v: Vec<T> = items.iter().cloned().collect();
    let mut rng = Rng::derive(seed, &[salt]);
    for i in (1..v.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        v.swap(i, j);
    }
    let n = v.len();
    let k = ((n as f64 * 0.15).ceil() as usize).max(1).min(n.saturating_sub(1) / 2).max(usize::from(n >= 3));
    v.into_iter()
        .enumerate()
        .map(|(i, x)| (x, if i < k { Split::Test } else if i < 2 * k { Split::Val } else { Split::Train }))
        .collect()
}

fn robot_salt(robot: &RobotId) -> u64 {
    temu_schemas::window::fnv1a64(robot.as_str().as_bytes())
}

fn random_split(seed: u64, robot: &RobotId, episode: u64) -> Split {
    let u = Rng::derive(seed, &[1, robot_salt(robot), episode]).uniform();
    if u < 0.70 {
        Split::Train
    } else if u < 0.85 {
        Split::Val
    } else {
        Split::Test
    }
}

/// The labelled episodes of every robot, with their splits.
struct Plan {
    robots: Vec<(RobotId, Vec<EpisodeRecord>, Vec<Splits>)>,
    object_splits: BTreeMap<String, Split>,
    pose_splits: BTreeMap<u8, Split>,
    excluded: u64,
}

fn plan(archive: &Archive, seed: u64) -> Result<Plan> {
    let mut robots = Vec::new();
    let mut excluded = 0;
    let mut objects = BTreeSet::new();
    let mut poses = BTreeSet::new();
    let mut all = Vec::new();
    for robot in archive.robots()? {
        let eps = archive.read_episodes(&robot)?;
        let (labelled, dropped): (Vec<_>, Vec<_>) =
            eps.into_iter().partition(|e| e.unstable.is_some() && e.phase_start(Phase::Stability).is_some());
        excluded += dropped.len() as u64;
        for e in &labelled {
            objects.insert(e.object.clone());
            poses.insert(e.pose);
        }
        all.push((robot, labelled));
    }
    let object_splits = hold_out(&objects, seed, 2);
    let pose_splits = hold_out(&poses, seed, 3);
    for (robot, eps) in all {
        let splits = eps
            .iter()
            .map(|e| Splits {
                random: random_split(seed, &robot, e.episode),
                objects: object_splits[&e.object],
                poses: pose_splits[&e.pose],
            })
            .collect();
        robots.push((robot, eps, splits));
    }
    Ok(Plan { robots, object_splits, pose_splits, excluded })
}

/// Which episodes of a robot one unit of parallel work covers, and the time
/// slice of the archive it reads.
#[derive(Debug, Clone)]
struct Chunk {
    robot: usize,
    /// Indices into the robot's episodes, by start time.
    members: Vec<usize>,
    /// `[from, to)`: everything any of their windows can hold — the reference
    /// history before the first episode's first window, up to the last end.
    from_ns: i64,
    to_ns: i64,
}

/// Splits each robot's episodes (by start) into chunks of `per` episodes;
/// with frame ends and a hop or a stride that makes which frames end
/// windows depend on the frames before (`hop_ns > 1`, `stride > 1`), a
/// robot is one chunk, read whole, as live.
fn chunks(plan: &Plan, spec: &WindowSpec, per: usize, sliding: bool, stride: u32) -> Vec<Chunk> {
    let chained = sliding && !spec.ends.is_grid() && (spec.hop_ns > 1 || stride > 1);
    let mut out = Vec::new();
    for (r, (_, eps, _)) in plan.robots.iter().enumerate() {
        let mut by_start: Vec<usize> = (0..eps.len()).collect();
        by_start.sort_by_key(|&i| eps[i].start_ns);
        // A robot is cut into at most `CHUNKS_PER_ROBOT` chunks (and chunks of at least `per` episodes):
        // each chunk also reads the reference history before it and whole row groups at its edges, so
        // fewer, longer chunks waste less; the count depends on the data only, never on the machine.
        let per = if chained { by_start.len().max(1) } else { per.max(by_start.len().div_ceil(CHUNKS_PER_ROBOT)).max(1) };
        for members in by_start.chunks(per) {
            let first = members.iter().map(|&i| eps[i].start_ns).min().unwrap_or(0);
            let last = members.iter().map(|&i| eps[i].end_ns).max().unwrap_or(0);
            let back = spec.history_ns.max(spec.span_ns()).saturating_add(spec.span_ns());
            out.push(Chunk { robot: r, members: members.to_vec(), from_ns: first.saturating_sub(back), to_ns: last.saturating_add(1) });
        }
    }
    if chained {
        // Read whole: nothing before or after the robot's episodes is left out.
        for c in &mut out {
            c.from_ns = i64::MIN;
            c.to_ns = i64::MAX;
        }
    }
    out
}

/// The image streams the spec has inputs for, in window input order.
fn image_streams(spec: &WindowSpec) -> Vec<Stream> {
    Stream::IMAGES.into_iter().filter(|s| spec.image(*s).is_some()).collect()
}

/// Each chunk's anchors: every robot's (in end order) split by the chunk its episode belongs to.
fn anchors_by_chunk(work: &[Chunk], per_robot: Vec<Vec<Anchor>>) -> Vec<Vec<Anchor>> {
    let chunk_of: std::collections::HashMap<(usize, usize), usize> =
        work.iter().enumerate().flat_map(|(ci, c)| c.members.iter().map(move |&e| ((c.robot, e), ci))).collect();
    let mut out = vec![Vec::new(); work.len()];
    for (r, anchors) in per_robot.into_iter().enumerate() {
        for a in anchors {
            if let Some(&ci) = chunk_of.get(&(r, a.episode)) {
                out[ci].push(a);
            }
        }
    }
    out
}

/// Runs the assembler over one chunk's slice of a robot's streams and calls
/// `each` with every anchored window's end, in end order, exactly when the
/// live service would take it (once the assembler is ready for its end, or
/// at the end of the data), with the assembler holding what it needs.
///
/// A window is a pure function of the samples stamped in `[end - history,
/// end)` (the assembler's contract), and the slice starts a history and a
/// span before its first episode: a chunk's windows are the ones a run over
/// the whole robot makes (`tests/python/test_dataset_pyarrow.py` checks it).
///
/// With frame ends ([`temu_schemas::window::Ends::Frames`]) and `sliding`,
/// the sliding anchors are the frames themselves, found as the live
/// [`temu_window::Streamer`] finds them: each accepted frame of that stream
/// stamped at least `hop_ns` after the last one taken ends a window at its
/// stamp + 1, kept when it lies in one of the chunk's episodes (as on the grid).
#[allow(clippy::too_many_arguments)]
fn windows_of_chunk(
    archive: &Archive,
    robot: &RobotId,
    spec: &WindowSpec,
    eps: &[EpisodeRecord],
    chunk: &Chunk,
    anchors: Vec<Anchor>,
    sliding: bool,
    stride: u32,
    dense_near_onset_ns: i64,
    mut each: impl FnMut(&Anchor, &Assembler) -> Result<()>,
) -> Result<()> {
    let mut asm = Assembler::new(spec.clone()).context("window spec")?;
    // Ties (two episodes can't share a time on one robot) keep decision first.
    let mut pending: BTreeMap<(i64, bool), Anchor> = anchors.into_iter().map(|a| ((a.end_ns, !a.decision), a)).collect();
    let mut frames = if sliding { FrameEnds::new(spec) } else { FrameEnds::off() };
    let mut thin = Thinning::new(stride, dense_near_onset_ns);
    // The chunk's episodes by start (they do not overlap on one robot): the one a frame end lies in, by bisection.
    let by_start = &chunk.members;
    // Exactly the streams the assembler uses (the live service's too), so that its emission rule waits
    // for the same streams and the reference sees the same gripper history.
    let streams: Vec<Stream> = asm.used_streams().collect();
    let reader = if (chunk.from_ns, chunk.to_ns) == (i64::MIN, i64::MAX) {
        MergedReader::new(archive, robot, &streams)?
    } else {
        MergedReader::between(archive, robot, &streams, chunk.from_ns, chunk.to_ns)?
    };
    for msg in reader {
        let msg = msg?;
        let verdict = asm.push(&msg);
        if let Some(end) = frames.offer(&asm, &msg, &verdict) {
            let k = by_start.partition_point(|&i| eps[i].start_ns + spec.span_ns() <= end);
            if let Some(&i) = k.checked_sub(1).and_then(|k| by_start.get(k)) {
                let e = &eps[i];
                if end <= e.end_ns && e.phase_start(Phase::Stability) != Some(end) && thin.keep(e, end) {
                    pending.entry((end, true)).or_insert(Anchor { end_ns: end, episode: i, decision: false });
                }
            }
        }
        let mut took = false;
        while let Some(entry) = pending.first_entry() {
            if !asm.ready(entry.key().0) {
                break;
            }
            let a = entry.remove();
            each(&a, &asm)?;
            took = true;
        }
        if took {
            // The earliest end still to come: the first pending one, and with frame ends the next frame's.
            let next_frame = frames.next_possible();
            let next = match (pending.keys().next().map(|k| k.0), next_frame) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            if let Some(n) = next {
                asm.evict(n);
            }
        }
    }
    for a in pending.into_values() {
        each(&a, &asm)?;
    }
    Ok(())
}

fn anchors_for(spec: &WindowSpec, eps: &[EpisodeRecord], sliding: bool) -> Vec<Anchor> {
    let mut v = Vec::new();
    for (i, e) in eps.iter().enumerate() {
        let decision = e.phase_start(Phase::Stability).expect("labelled episodes have a stability start");
        v.push(Anchor { end_ns: decision, episode: i, decision: true });
        if sliding && spec.ends.is_grid() {
            let first = e.start_ns + spec.span_ns();
            for end in temu_window::hop_ends(first, e.end_ns, spec.hop_ns) {
                if end != decision {
                    v.push(Anchor { end_ns: end, episode: i, decision: false });
                }
            }
        }
    }
    v
}

/// Whether a window ending at `end_ns` has its last instant within `within_ns` of the episode's slip onset.
fn near_onset(e: &EpisodeRecord, end_ns: i64, within_ns: i64) -> bool {
    within_ns > 0 && e.slip_onset_ns.is_some_and(|o| (i128::from(end_ns) - 1 - i128::from(o)).abs() <= i128::from(within_ns))
}

/// `--stride` and `--dense-near-onset-ms`: of a robot's sliding windows, in end order, keeps one in
/// `stride` and every one near its episode's slip onset.
struct Thinning {
    stride: u64,
    dense_near_onset_ns: i64,
    seen: u64,
}

impl Thinning {
    fn new(stride: u32, dense_near_onset_ns: i64) -> Thinning {
        Thinning { stride: u64::from(stride.max(1)), dense_near_onset_ns, seen: 0 }
    }

    /// Whether the next sliding window (of episode `e`, ending at `end_ns`) is kept.
    fn keep(&mut self, e: &EpisodeRecord, end_ns: i64) -> bool {
        self.seen += 1;
        (self.seen - 1) % self.stride == 0 || near_onset(e, end_ns, self.dense_near_onset_ns)
    }
}

/// Keeps the grid's sliding anchors [`Thinning`] keeps (decision anchors all stay).
fn strided(mut anchors: Vec<Anchor>, stride: u32, eps: &[EpisodeRecord], dense_near_onset_ns: i64) -> Vec<Anchor> {
    let mut thin = Thinning::new(stride, dense_near_onset_ns);
    anchors.sort_by_key(|a| (a.end_ns, !a.decision));
    anchors.retain(|a| a.decision || thin.keep(&eps[a.episode], a.end_ns));
    anchors
}

/// Per-channel running sums for the normalisation pass (f64, fixed order).
#[derive(Default)]
struct Moments {
    n: Vec<f64>,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl Moments {
    fn new(dim: usize) -> Moments {
        Moments { n: vec![0.0; dim], sum: vec![0.0; dim], sq: vec![0.0; dim] }
    }

    /// Adds an input `[T, …, dim]` over its unmasked timesteps.
    fn add(&mut self, data: &[f32], mask: &[u8], dim: usize) {
        let per_t = data.len() / mask.len().max(1);
        for (t, m) in mask.iter().enumerate() {
            if *m == 0 {
                continue;
            }
            for (k, v) in data[t * per_t..(t + 1) * per_t].iter().enumerate() {
                let c = k % dim;
                self.n[c] += 1.0;
                self.sum[c] += *v as f64;
                self.sq[c] += (*v as f64) * (*v as f64);
            }
        }
    }

    fn mean_std<const D: usize>(&self) -> ([f32; D], [f32; D]) {
        let mut mean = [0f32; D];
        let mut std = [1f32; D];
        for c in 0..D {
            if self.n[c] > 1.0 {
                let m = self.sum[c] / self.n[c];
                let var = (self.sq[c] / self.n[c] - m * m).max(0.0);
                mean[c] = m as f32;
                // A constant channel keeps std 1: it carries no information to scale.
                std[c] = if var.sqrt() > 1e-6 { var.sqrt() as f32 } else { 1.0 };
            }
        }
        (mean, std)
    }
}

/// The split rules, in the order of `split_random`, `split_objects`, `split_poses`.
pub const SPLIT_RULES: [&str; 3] = ["random", "objects", "poses"];

/// Normalisation statistics accumulated in the one fixed order (robots in
/// order, each robot's training decision windows of a split rule in end
/// order), whichever layout, chunking or thread count built them.
struct Stats {
    ft: Moments,
    proprio: Moments,
}

impl Stats {
    fn new() -> Stats {
        Stats { ft: Moments::new(FT_DIM), proprio: Moments::new(PROPRIO_DIM) }
    }

    /// Adds a window's raw `ft` and `proprio` (each `(values, mask)`).
    fn add(&mut self, ft: Option<(&[f32], &[u8])>, proprio: Option<(&[f32], &[u8])>) {
        if let Some((v, m)) = ft {
            self.ft.add(v, m, FT_DIM);
        }
        if let Some((v, m)) = proprio {
            self.proprio.add(v, m, PROPRIO_DIM);
        }
    }

    fn finish(&self) -> Normalization {
        let (ft_mean, ft_std) = self.ft.mean_std::<FT_DIM>();
        let (proprio_mean, proprio_std) = self.proprio.mean_std::<PROPRIO_DIM>();
        Normalization { ft_mean, ft_std, proprio_mean, proprio_std }
    }
}

/// Raw `ft` and `proprio` of a window's refs, as [`Stats::add`] takes them.
fn raw_numeric(r: &WindowRefs) -> (Option<(&[f32], &[u8])>, Option<(&[f32], &[u8])>) {
    (r.ft.as_ref().map(|(v, m)| (v.as_slice(), m.as_slice())), r.proprio.as_ref().map(|(v, m)| (v.as_slice(), m.as_slice())))
}

/// Runs `work` on every chunk on `threads` threads and hands the results to
/// `merge` in chunk order (so that the output is the same for any thread
/// count). At most `2 × threads` results wait to be merged; the first error
/// stops the work.
fn in_order<T: Send>(
    threads: usize,
    n: usize,
    work: impl Fn(usize) -> Result<T> + Sync,
    mut merge: impl FnMut(usize, T) -> Result<()>,
) -> Result<()> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::{mpsc, Condvar, Mutex};
    let threads = threads.clamp(1, n.max(1));
    let window = 2 * threads;
    let next = AtomicUsize::new(0);
    let merged = (Mutex::new(0usize), Condvar::new());
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = mpsc::channel::<(usize, Result<T>)>();
        for _ in 0..threads {
            let tx = tx.clone();
            let (next, merged, stop, work) = (&next, &merged, &stop, &work);
            scope.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= n || stop.load(Ordering::SeqCst) {
                    return;
                }
                // Bounded memory: wait until chunk i is within `window` of the merge.
                let mut m = merged.0.lock().unwrap_or_else(|e| e.into_inner());
                while i >= *m + window && !stop.load(Ordering::SeqCst) {
                    m = merged.1.wait(m).unwrap_or_else(|e| e.into_inner());
                }
                drop(m);
                // A panic in the work (a library's) is this chunk's error: the merge stops at it and
                // the other workers are released, instead of waiting for a chunk that never comes.
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(i)))
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("dataset build: chunk {i} panicked (see the message above)")));
                if tx.send((i, r)).is_err() {
                    return;
                }
            });
        }
        drop(tx);
        let mut waiting = BTreeMap::new();
        let mut expect = 0usize;
        let result = (|| -> Result<()> {
            for (i, r) in rx.iter() {
                waiting.insert(i, r);
                while let Some(r) = waiting.remove(&expect) {
                    merge(expect, r?)?;
                    expect += 1;
                    *merged.0.lock().unwrap_or_else(|e| e.into_inner()) = expect;
                    merged.1.notify_all();
                }
            }
            Ok(())
        })();
        stop.store(true, Ordering::SeqCst);
        merged.1.notify_all();
        result?;
        if expect != n {
            bail!("dataset build: a worker stopped before its chunk was done ({expect} of {n} merged)");
        }
        Ok(())
    })
}

/// Normalisation constants from the training windows of the random split
/// (a pass of its own, for the rows layout: its values are written standardised).
fn normalization(archive: &Archive, spec: &WindowSpec, plan: &Plan, threads: usize, per: usize) -> Result<Normalization> {
    let mut stats_spec = spec.clone();
    stats_spec.images.clear();
    stats_spec.ends = Ends::Grid;
    stats_spec.normalization = None;
    let work = chunks(plan, &stats_spec, per, false, 1);
    let train = plan
        .robots
        .iter()
        .map(|(_, eps, splits)| anchors_for(&stats_spec, eps, false).into_iter().filter(|a| splits[a.episode].random == Split::Train).collect())
        .collect();
    let anchors = anchors_by_chunk(&work, train);
    let mut stats = Stats::new();
    in_order(
        threads,
        work.len(),
        |i| {
            let c = &work[i];
            let (robot, eps, _) = &plan.robots[c.robot];
            let mut out = Vec::new();
            windows_of_chunk(archive, robot, &stats_spec, eps, c, anchors[i].clone(), false, 1, 0, |a, asm| {
                out.push(asm.refs(a.end_ns));
                Ok(())
            })?;
            Ok(out)
        },
        |_, refs| {
            for r in &refs {
                let (ft, pr) = raw_numeric(r);
                stats.add(ft, pr);
            }
            Ok(())
        },
    )?;
    Ok(stats.finish())
}

/// How `temu dataset build` stores windows (README "The dataset builder").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// Each prepared frame once (`frames/<input>/`, planar u8), windows as
    /// rows of frame indices plus raw `ft` / `proprio` (dataset version 2).
    #[default]
    Frames,
    /// One row per window with every input as the model's f32 tensor
    /// (dataset version 1, the layout before 2026-12-18).
    Rows,
}

impl Layout {
    pub fn name(self) -> &'static str {
        match self {
            Layout::Frames => "frames",
            Layout::Rows => "rows",
        }
    }

    fn version(self) -> u32 {
        match self {
            Layout::Frames => 2,
            Layout::Rows => 1,
        }
    }
}

impl std::str::FromStr for Layout {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Layout, String> {
        match s {
            "frames" => Ok(Layout::Frames),
            "rows" => Ok(Layout::Rows),
            other => Err(format!("unknown dataset layout {other:?} (frames | rows)")),
        }
    }
}

/// Episodes per unit of parallel work by default. Fixed (not derived from
/// the thread count) so that a dataset's bytes do not depend on the machine.
pub const CHUNK_EPISODES: usize = 32;
/// … and at most this many chunks per robot (longer chunks for robots with many episodes).
pub const CHUNKS_PER_ROBOT: usize = 16;

/// One window of a chunk, ready to be written.
enum Made {
    /// Frames layout: per image input the chunk-local frame index of each
    /// slot (−1: none) and of its reference (−1: none); `refs` keeps the
    /// masks and the raw numeric inputs.
    Refs { slots: Vec<Vec<i64>>, reference: Vec<i64>, refs: WindowRefs },
    /// Rows layout: the window itself.
    Window(Window),
}

/// What a chunk made: its windows in end order and (frames layout) how
/// many frames of each image input it stored, in first-use order.
struct ChunkOut {
    robot: usize,
    episodes: u64,
    windows: Vec<(Anchor, Made)>,
    frames: Vec<u64>,
}

/// The `frames/<input>/part-<chunk>.parquet` tables, one part per chunk
/// that stores frames, written by the chunk's worker: `robot` utf8,
/// `stamp_ns` int64 (the frame's stamp plus the spec's clock offset),
/// `pixels` fixed_size_binary[3·H·W] (planar u8 at the spec's size; field
/// metadata `temu.shape`). A window's index counts rows over the parts in
/// name order.
fn frames_schema(plane: usize, shape: [u32; 3]) -> SchemaRef {
    let meta = [("temu.shape".to_string(), serde_json::to_string(&shape).expect("ints"))].into_iter().collect();
    Arc::new(Schema::new(vec![
        Field::new("robot", DataType::Utf8, false),
        Field::new("stamp_ns", DataType::Int64, false),
        Field::new("pixels", DataType::FixedSizeBinary(plane as i32), false).with_metadata(meta),
    ]))
}

/// One chunk's frames of one input, written as they are first used to
/// `dir/part-<chunk>.parquet` in batches of [`FrameStore::BATCH`] frames
/// (bounded memory; nothing is written for an input the chunk never uses).
struct FrameStore {
    dir: PathBuf,
    chunk: usize,
    robot: RobotId,
    plane: usize,
    schema: SchemaRef,
    writer: Option<(ArrowWriter<File>, PathBuf)>,
    stamps: Vec<i64>,
    pixels: Vec<u8>,
    rows: u64,
}

impl FrameStore {
    const BATCH: usize = 1024;

    fn new(dir: PathBuf, chunk: usize, robot: &RobotId, shape: [u32; 3]) -> FrameStore {
        let plane = shape.iter().product::<u32>() as usize;
        FrameStore {
            dir,
            chunk,
            robot: robot.clone(),
            plane,
            schema: frames_schema(plane, shape),
            writer: None,
            stamps: Vec::new(),
            pixels: Vec::new(),
            rows: 0,
        }
    }

    /// Stores a frame; returns its index in the chunk.
    fn push(&mut self, stamp: i64, px: &[u8]) -> Result<i64> {
        if self.pixels.capacity() == 0 {
            self.pixels.reserve_exact(Self::BATCH * self.plane);
        }
        self.stamps.push(stamp);
        self.pixels.extend_from_slice(px);
        self.rows += 1;
        if self.stamps.len() >= Self::BATCH {
            self.flush()?;
        }
        Ok(self.rows as i64 - 1)
    }

    fn flush(&mut self) -> Result<()> {
        use arrow::array::FixedSizeBinaryArray;
        if self.stamps.is_empty() {
            return Ok(());
        }
        if self.writer.is_none() {
            let temp = self.dir.join(format!(".part-{:06}.parquet.inprogress", self.chunk));
            let file = File::create(&temp).with_context(|| format!("creating {}", temp.display()))?;
            self.writer = Some((ArrowWriter::try_new(file, self.schema.clone(), Some(dataset_properties(Self::BATCH)?))?, temp));
        }
        let n = self.stamps.len();
        // The pixels were gathered contiguously: the array takes that buffer as it is (no copy).
        let pixels = std::mem::take(&mut self.pixels);
        let pixels = FixedSizeBinaryArray::try_new(self.plane as i32, arrow::buffer::Buffer::from_vec(pixels), None)?;
        let names = arrow::array::StringArray::from_iter_values(std::iter::repeat_n(self.robot.as_str(), n));
        let stamps = arrow::array::Int64Array::from(std::mem::take(&mut self.stamps));
        let batch = RecordBatch::try_new(self.schema.clone(), vec![Arc::new(names), Arc::new(stamps), Arc::new(pixels)])?;
        self.writer.as_mut().expect("opened above").0.write(&batch)?;
        Ok(())
    }

    /// Writes what is left and publishes the part; returns the rows stored.
    fn finish(mut self) -> Result<u64> {
        self.flush()?;
        if let Some((w, temp)) = self.writer.take() {
            let file = w.into_inner()?;
            file.sync_all()?;
            drop(file);
            std::fs::rename(&temp, self.dir.join(format!("part-{:06}.parquet", self.chunk)))?;
        }
        Ok(self.rows)
    }
}

/// A column of one image input's frame indices, or of an input's values.
enum Column {
    F32(FixedSizeListBuilder<Float32Builder>),
    Index(FixedSizeListBuilder<Int64Builder>),
}

/// Row builders for the windows table.
struct Rows {
    schema: SchemaRef,
    names: Vec<String>,
    /// Per input: is it an image input (frames layout: indices), its position among the image inputs.
    image_of: Vec<Option<usize>>,
    robot: StringBuilder,
    episode: UInt64Builder,
    end: Int64Builder,
    kind: StringBuilder,
    label: UInt8Builder,
    object: StringBuilder,
    pose: UInt8Builder,
    force: Float32Builder,
    onset: Int64Builder,
    to_onset: Int64Builder,
    phase: StringBuilder,
    oracle: Float32Builder,
    observable_oracle: Float32Builder,
    /// `slipping` / `since_slip_ns` are written ([`BuildOptions::slip_state`]).
    slip_state: bool,
    slipping: BooleanBuilder,
    since_slip: Int64Builder,
    splits: [StringBuilder; 3],
    reference: BooleanBuilder,
    non_finite: UInt32Builder,
    inputs: Vec<Column>,
    masks: Vec<FixedSizeListBuilder<UInt8Builder>>,
    /// Frames layout: per image input, the frame subtracted from it (−1: none).
    references: Vec<Int64Builder>,
    len: usize,
}

fn table_schema(spec: &WindowSpec, layout: Layout, slip_state: bool) -> SchemaRef {
    let mut fields = vec![
        Field::new("robot", DataType::Utf8, false),
        Field::new("episode", DataType::UInt64, false),
        Field::new("end_ns", DataType::Int64, false),
        Field::new("kind", DataType::Utf8, false),
        Field::new("label", DataType::UInt8, false),
        Field::new("object", DataType::Utf8, false),
        Field::new("pose", DataType::UInt8, false),
        Field::new("force_level_n", DataType::Float32, false),
        Field::new("slip_onset_ns", DataType::Int64, true),
        Field::new("time_to_onset_ns", DataType::Int64, true),
        Field::new("phase", DataType::Utf8, false),
        Field::new("oracle_p_unstable", DataType::Float32, true),
        Field::new("observable_oracle_p_unstable", DataType::Float32, true),
    ];
    if slip_state {
        fields.push(Field::new("slipping", DataType::Boolean, true));
        fields.push(Field::new("since_slip_ns", DataType::Int64, true));
    }
    fields.extend([
        Field::new("split_random", DataType::Utf8, false),
        Field::new("split_objects", DataType::Utf8, false),
        Field::new("split_poses", DataType::Utf8, false),
        Field::new("reference_found", DataType::Boolean, false),
        Field::new("dropped_non_finite", DataType::UInt32, false),
    ]);
    let image_names: Vec<&str> = image_streams(spec).iter().map(|s| s.name()).collect();
    for name in spec.input_names() {
        let shape = spec.input_shape(name).expect("named by the spec");
        let len: u32 = shape.iter().product();
        let meta = [("temu.shape".to_string(), serde_json::to_string(&shape).expect("ints"))].into_iter().collect();
        let image = image_names.contains(&name);
        match layout {
            Layout::Frames if image => {
                let slots = (shape[0] * shape[1] / 3) as i32;
                fields.push(
                    Field::new(
                        format!("{name}_frames"),
                        DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Int64, false)), slots),
                        false,
                    )
                    .with_metadata(meta),
                );
                fields.push(Field::new(format!("{name}_reference"), DataType::Int64, false));
            }
            _ => fields.push(
                Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), len as i32), false)
                    .with_metadata(meta),
            ),
        }
        fields.push(Field::new(
            format!("{name}_mask"),
            DataType::FixedSizeList(Arc::new(Field::new("item", DataType::UInt8, false)), spec.timesteps as i32),
            false,
        ));
    }
    // The frames layout learns its normalisation during the build: its spec is added to the file's
    // metadata when the build ends (`temu.window_spec`, as here for the rows layout).
    let mut meta: std::collections::HashMap<String, String> = [("temu.layout".to_string(), layout.name().to_string())].into_iter().collect();
    if layout == Layout::Rows {
        meta.insert("temu.window_spec".to_string(), spec.to_json());
    }
    Arc::new(Schema::new(fields).with_metadata(meta))
}

impl Rows {
    fn new(spec: &WindowSpec, layout: Layout, slip_state: bool) -> Rows {
        let names: Vec<String> = spec.input_names().into_iter().map(String::from).collect();
        let images: Vec<&str> = image_streams(spec).iter().map(|s| s.name()).collect();
        let image_of: Vec<Option<usize>> = names.iter().map(|n| images.iter().position(|i| i == n)).collect();
        let inputs = names
            .iter()
            .zip(&image_of)
            .map(|(n, img)| {
                let shape = spec.input_shape(n).expect("named by the spec");
                match (layout, img) {
                    (Layout::Frames, Some(_)) => Column::Index(
                        FixedSizeListBuilder::new(Int64Builder::new(), (shape[0] * shape[1] / 3) as i32)
                            .with_field(Arc::new(Field::new("item", DataType::Int64, false))),
                    ),
                    _ => Column::F32(
                        FixedSizeListBuilder::new(Float32Builder::new(), shape.iter().product::<u32>() as i32)
                            .with_field(Arc::new(Field::new("item", DataType::Float32, false))),
                    ),
                }
            })
            .collect();
        let masks = names
            .iter()
            .map(|_| {
                FixedSizeListBuilder::new(UInt8Builder::new(), spec.timesteps as i32)
                    .with_field(Arc::new(Field::new("item", DataType::UInt8, false)))
            })
            .collect();
        Rows {
            schema: table_schema(spec, layout, slip_state),
            slip_state,
            references: images.iter().map(|_| Int64Builder::new()).collect(),
            names,
            image_of,
            robot: StringBuilder::new(),
            episode: UInt64Builder::new(),
            end: Int64Builder::new(),
            kind: StringBuilder::new(),
            label: UInt8Builder::new(),
            object: StringBuilder::new(),
            pose: UInt8Builder::new(),
            force: Float32Builder::new(),
            onset: Int64Builder::new(),
            to_onset: Int64Builder::new(),
            phase: StringBuilder::new(),
            oracle: Float32Builder::new(),
            observable_oracle: Float32Builder::new(),
            slipping: BooleanBuilder::new(),
            since_slip: Int64Builder::new(),
            splits: [StringBuilder::new(), StringBuilder::new(), StringBuilder::new()],
            reference: BooleanBuilder::new(),
            non_finite: UInt32Builder::new(),
            inputs,
            masks,
            len: 0,
        }
    }

    /// One window; `offsets` are the frame tables' index offsets of its chunk (frames layout).
    fn push(&mut self, robot: &RobotId, e: &EpisodeRecord, s: &Splits, a: &Anchor, made: &Made, offsets: &[i64]) -> Result<()> {
        let (end_ns, reference_found, dropped) = match made {
            Made::Refs { refs, .. } => (refs.end_ns, refs.reference.is_some(), refs.dropped_non_finite),
            Made::Window(w) => (w.end_ns, w.reference_found, w.dropped_non_finite),
        };
        self.robot.append_value(robot.as_str());
        self.episode.append_value(e.episode);
        self.end.append_value(end_ns);
        self.kind.append_value(if a.decision { "decision" } else { "sliding" });
        self.label.append_value(u8::from(e.unstable == Some(true)));
        self.object.append_value(&e.object);
        self.pose.append_value(e.pose);
        self.force.append_value(e.force_level_n);
        self.onset.append_option(e.slip_onset_ns);
        self.to_onset.append_option(e.slip_onset_ns.map(|o| o - end_ns));
        self.phase.append_value(phase_at(e, end_ns - 1));
        self.oracle.append_option(e.oracle_p_unstable);
        self.observable_oracle.append_option(e.observable_oracle_p_unstable);
        if self.slip_state {
            self.slipping.append_option(e.slipping_at(end_ns - 1));
            self.since_slip.append_option(e.since_slip_ns(end_ns - 1));
        }
        for (b, split) in self.splits.iter_mut().zip([s.random, s.objects, s.poses]) {
            b.append_value(split.name());
        }
        self.reference.append_value(reference_found);
        self.non_finite.append_value(dropped);
        for i in 0..self.names.len() {
            let name = &self.names[i];
            let (values, mask): (std::borrow::Cow<'_, [f32]>, &[u8]) = match (made, self.image_of[i]) {
                (Made::Refs { slots, reference, refs }, Some(k)) => {
                    let Column::Index(b) = &mut self.inputs[i] else { bail!("input `{name}`: an index column expected") };
                    let global = |x: i64| if x < 0 { -1 } else { x + offsets[k] };
                    b.values().extend(slots[k].iter().map(|&x| Some(global(x))));
                    b.append(true);
                    self.references[k].append_value(global(reference[k]));
                    self.masks[i].values().append_slice(&refs.images[k].mask);
                    self.masks[i].append(true);
                    continue;
                }
                (Made::Refs { refs, .. }, None) => {
                    let raw = if name == FT_INPUT { refs.ft.as_ref() } else { refs.proprio.as_ref() };
                    let (v, m) = raw.with_context(|| format!("window lacks input `{name}`"))?;
                    (std::borrow::Cow::Borrowed(v.as_slice()), m.as_slice())
                }
                (Made::Window(w), _) => {
                    let input = w.input(name).with_context(|| format!("window lacks input `{name}`"))?;
                    // The model's f32 values (images: pixel/255, tactile minus its reference).
                    let v = match &input.data {
                        temu_schemas::window::Tensor::F32(v) => std::borrow::Cow::Borrowed(v.as_slice()),
                        _ => std::borrow::Cow::Owned(input.values()),
                    };
                    (v, input.mask.as_slice())
                }
            };
            let Column::F32(b) = &mut self.inputs[i] else { bail!("input `{name}`: a value column expected") };
            b.values().append_slice(&values);
            b.append(true);
            self.masks[i].values().append_slice(mask);
            self.masks[i].append(true);
        }
        self.len += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<RecordBatch> {
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(self.robot.finish()),
            Arc::new(self.episode.finish()),
            Arc::new(self.end.finish()),
            Arc::new(self.kind.finish()),
            Arc::new(self.label.finish()),
            Arc::new(self.object.finish()),
            Arc::new(self.pose.finish()),
            Arc::new(self.force.finish()),
            Arc::new(self.onset.finish()),
            Arc::new(self.to_onset.finish()),
            Arc::new(self.phase.finish()),
            Arc::new(self.oracle.finish()),
            Arc::new(self.observable_oracle.finish()),
        ];
        if self.slip_state {
            cols.push(Arc::new(self.slipping.finish()));
            cols.push(Arc::new(self.since_slip.finish()));
        }
        for b in &mut self.splits {
            cols.push(Arc::new(b.finish()));
        }
        cols.push(Arc::new(self.reference.finish()));
        cols.push(Arc::new(self.non_finite.finish()));
        for i in 0..self.names.len() {
            match &mut self.inputs[i] {
                Column::F32(b) => cols.push(Arc::new(b.finish())),
                Column::Index(b) => {
                    cols.push(Arc::new(b.finish()));
                    let k = self.image_of[i].expect("index columns are image inputs");
                    cols.push(Arc::new(self.references[k].finish()));
                }
            }
            cols.push(Arc::new(self.masks[i].finish()));
        }
        self.len = 0;
        Ok(RecordBatch::try_new(self.schema.clone(), cols)?)
    }
}

/// The phase the episode is in at `t`: the latest of [`TIMED_PHASES`]
/// started at or before it, `none` before the first.
fn phase_at(e: &EpisodeRecord, t: i64) -> &'static str {
    TIMED_PHASES
        .iter()
        .zip(e.phase_start_ns)
        .filter(|(_, s)| s.is_some_and(|s| s <= t))
        .max_by_key(|(_, s)| *s)
        .map_or("none", |(p, _)| p.name())
}

/// `dataset.json`.
#[derive(Debug, Serialize)]
struct DatasetInfo<'a> {
    format: &'static str,
    version: u32,
    layout: Layout,
    archive: String,
    archive_source: &'a serde_json::Value,
    seed: u64,
    /// The build's thinning of sliding windows (`--stride`, `--dense-near-onset-ms`).
    stride: u32,
    dense_near_onset_ns: i64,
    /// `--slip-state`: the windows carry `slipping` / `since_slip_ns` (absent when off).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    slip_state: bool,
    spec_id: String,
    inputs: BTreeMap<&'static str, Vec<u32>>,
    /// Frames layout: rows of each `frames/<input>/` table, and how `ft` /
    /// `proprio` are stored (`raw`: standardise with `spec.json`'s
    /// normalisation at present timesteps, as the windowing core does).
    #[serde(skip_serializing_if = "Option::is_none")]
    frames: Option<BTreeMap<&'static str, FrameTableInfo>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    values: Option<BTreeMap<&'static str, &'static str>>,
    /// Chunks of the parallel build (a frame used by two of them is stored in both).
    chunks: usize,
    /// Frames layout: per split rule, the id of `specs/<rule>.json` (the spec
    /// with that rule's training statistics).
    #[serde(skip_serializing_if = "Option::is_none")]
    split_specs: Option<BTreeMap<&'static str, String>>,
    summary: &'a BuildSummary,
    split_counts: BTreeMap<String, BTreeMap<&'static str, u64>>,
    objects: BTreeMap<String, Split>,
    poses: BTreeMap<u8, Split>,
}

#[derive(Debug, Serialize)]
struct FrameTableInfo {
    rows: u64,
    shape: [u32; 3],
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("inprogress");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The Parquet settings of dataset files: zstd-1, no dictionaries (tensor
/// values and frame indices rarely repeat; a dictionary only costs time).
fn dataset_properties(row_group_rows: usize) -> Result<WriterProperties> {
    Ok(WriterProperties::builder()
        .set_compression(parquet::basic::Compression::ZSTD(parquet::basic::ZstdLevel::try_new(1)?))
        .set_max_row_group_row_count(Some(row_group_rows))
        .set_dictionary_enabled(false)
        .set_created_by(format!("temu {}", env!("CARGO_PKG_VERSION")))
        .build())
}

/// One chunk's windows (and, frames layout, the frames they use).
fn make_chunk(
    archive: &Archive,
    plan: &Plan,
    spec: &WindowSpec,
    opts: &BuildOptions,
    c: &Chunk,
    chunk_index: usize,
    anchors: Vec<Anchor>,
) -> Result<ChunkOut> {
    let (robot, eps, _) = &plan.robots[c.robot];
    let images = image_streams(spec);
    let mut out = ChunkOut { robot: c.robot, episodes: c.members.len() as u64, windows: Vec::new(), frames: Vec::new() };
    let mut frames: Vec<FrameStore> = images
        .iter()
        .map(|s| {
            let i = spec.image(*s).expect("an image input");
            FrameStore::new(opts.out.join("frames").join(s.name()), chunk_index, robot, [3, i.height, i.width])
        })
        .collect();
    let mut index: Vec<std::collections::HashMap<i64, i64>> = vec![Default::default(); images.len()];
    windows_of_chunk(archive, robot, spec, eps, c, anchors, opts.sliding, opts.stride, opts.dense_near_onset_ns, |a, asm| {
        let made = match opts.layout {
            Layout::Rows => Made::Window(asm.window(a.end_ns)),
            Layout::Frames => {
                let refs = asm.refs(a.end_ns);
                let mut slots = Vec::with_capacity(images.len());
                let mut reference = Vec::with_capacity(images.len());
                for (k, r) in refs.images.iter().enumerate() {
                    let mut take = |stamp: Option<i64>| -> Result<i64> {
                        let Some(stamp) = stamp else { return Ok(-1) };
                        if let Some(&i) = index[k].get(&stamp) {
                            return Ok(i);
                        }
                        let px = asm.frame(r.stream, stamp).with_context(|| format!("{} frame at {stamp} named but not buffered", r.stream))?;
                        let i = frames[k].push(stamp, px)?;
                        index[k].insert(stamp, i);
                        Ok(i)
                    };
                    slots.push(r.slots.iter().map(|&s| take(s)).collect::<Result<Vec<i64>>>()?);
                    reference.push(take(r.reference_ns)?);
                }
                Made::Refs { slots, reference, refs }
            }
        };
        out.windows.push((a.clone(), made));
        Ok(())
    })?;
    for store in frames {
        out.frames.push(store.finish()?);
    }
    Ok(out)
}

/// Builds the dataset. `progress(done, total)` is called as episodes are done.
pub fn build(opts: &BuildOptions, mut progress: impl FnMut(u64, u64)) -> Result<BuildSummary> {
    opts.spec.validate().context("window spec")?;
    if opts.stride == 0 {
        bail!("stride must be at least 1");
    }
    if opts.out.exists() && std::fs::read_dir(&opts.out)?.next().is_some() {
        bail!("{}: output directory exists and is not empty; choose a new directory (nothing was overwritten)", opts.out.display());
    }
    let archive = Archive::open(&opts.archive).map_err(|e| anyhow::anyhow!("{e}"))?;
    let plan = plan(&archive, opts.seed)?;
    let total: u64 = plan.robots.iter().map(|(_, e, _)| e.len() as u64).sum();
    if total == 0 {
        bail!("{}: no episode with a stability label: nothing to build", opts.archive.display());
    }
    let threads = if opts.threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { opts.threads };
    let per = if opts.chunk_episodes == 0 { CHUNK_EPISODES } else { opts.chunk_episodes };
    let mut spec = opts.spec.clone();
    // Rows hold standardised values: the statistics come first. Frames hold raw values: the statistics are
    // taken from the same pass, in the same order.
    let stats_here = spec.normalization.is_none() && opts.layout == Layout::Frames;
    if spec.normalization.is_none() && opts.layout == Layout::Rows {
        spec.normalization = Some(normalization(&archive, &spec, &plan, threads, per)?);
    }
    let windows_dir = opts.out.join("windows");
    std::fs::create_dir_all(&windows_dir).with_context(|| format!("creating {}", windows_dir.display()))?;
    let part = windows_dir.join("part-000000.parquet");
    let temp = windows_dir.join(".part-000000.parquet.inprogress");
    let props = dataset_properties(1024)?;
    let images = image_streams(&spec);
    // Frames layout: rows stored so far per image input (a chunk's indices are offset by them).
    let mut frame_rows: Option<Vec<u64>> = None;
    if opts.layout == Layout::Frames {
        for s in &images {
            let dir = opts.out.join("frames").join(s.name());
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        frame_rows = Some(vec![0; images.len()]);
    }
    let mut rows = Rows::new(&spec, opts.layout, opts.slip_state);
    let mut writer = ArrowWriter::try_new(File::create(&temp)?, rows.schema.clone(), Some(props))?;
    let mut summary = BuildSummary { spec_id: spec.id(), episodes_excluded: plan.excluded, ..Default::default() };
    let mut split_counts: BTreeMap<String, BTreeMap<&'static str, u64>> = BTreeMap::new();
    // Per split rule (random, objects, poses), over that rule's training windows.
    let mut stats = [Stats::new(), Stats::new(), Stats::new()];
    let mut done = 0u64;

    let work = chunks(&plan, &spec, per, opts.sliding, opts.stride);
    // The grid's anchors, thinned per robot in end order before the robot is split into chunks.
    let anchors: Vec<Vec<Anchor>> = plan
        .robots
        .iter()
        .map(|(_, eps, _)| strided(anchors_for(&spec, eps, opts.sliding), opts.stride, eps, opts.dense_near_onset_ns))
        .collect();
    let anchors = anchors_by_chunk(&work, anchors);
    let spec_ref = &spec;
    in_order(
        threads,
        work.len(),
        |ci| make_chunk(&archive, &plan, spec_ref, opts, &work[ci], ci, anchors[ci].clone()),
        |_, chunk| {
            let (robot, eps, splits) = &plan.robots[chunk.robot];
            let offsets: Vec<i64> = match &mut frame_rows {
                Some(rows) => {
                    let o = rows.iter().map(|&r| r as i64).collect();
                    for (r, n) in rows.iter_mut().zip(&chunk.frames) {
                        *r += n;
                    }
                    o
                }
                None => Vec::new(),
            };
            for (a, made) in &chunk.windows {
                let e = &eps[a.episode];
                let s = &splits[a.episode];
                rows.push(robot, e, s, a, made, &offsets)?;
                summary.windows += 1;
                if a.decision {
                    summary.decision_windows += 1;
                    summary.episodes_labelled += 1;
                    summary.unstable += u64::from(e.unstable == Some(true));
                    for (rule, split) in [("random", s.random), ("objects", s.objects), ("poses", s.poses)] {
                        *split_counts.entry(rule.to_string()).or_default().entry(split.name()).or_default() += 1;
                    }
                    if stats_here {
                        if let Made::Refs { refs, .. } = made {
                            let (ft, pr) = raw_numeric(refs);
                            for (st, split) in stats.iter_mut().zip([s.random, s.objects, s.poses]) {
                                if split == Split::Train {
                                    st.add(ft, pr);
                                }
                            }
                        }
                    }
                } else {
                    summary.sliding_windows += 1;
                }
                if rows.len >= 1024 {
                    writer.write(&rows.finish()?)?;
                }
            }
            done += chunk.episodes;
            progress(done, total);
            Ok(())
        },
    )?;
    if rows.len > 0 {
        writer.write(&rows.finish()?)?;
    }
    let mut split_specs = BTreeMap::new();
    if stats_here {
        let specs_dir = opts.out.join("specs");
        std::fs::create_dir_all(&specs_dir).with_context(|| format!("creating {}", specs_dir.display()))?;
        for (rule, st) in SPLIT_RULES.iter().zip(&stats) {
            let mut s = spec.clone();
            s.normalization = Some(st.finish());
            write_atomic(&specs_dir.join(format!("{rule}.json")), s.to_json().as_bytes())?;
            split_specs.insert(*rule, s.id());
        }
        spec.normalization = Some(stats[0].finish());
        summary.spec_id = spec.id();
    }
    // The windows carry the spec they were built with (its id changes with the statistics).
    if opts.layout == Layout::Frames {
        writer.append_key_value_metadata(parquet::file::metadata::KeyValue::new("temu.window_spec".to_string(), spec.to_json()));
    }
    let file = writer.into_inner()?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(&temp, &part)?;
    let frames = frame_rows.map(|counts| {
        images
            .iter()
            .zip(counts)
            .map(|(s, rows)| {
                let i = spec.image(*s).expect("an image input");
                (s.name(), FrameTableInfo { rows, shape: [3, i.height, i.width] })
            })
            .collect()
    });
    write_atomic(&opts.out.join("spec.json"), spec.to_json().as_bytes())?;
    let info = DatasetInfo {
        format: "temu-dataset",
        version: opts.layout.version(),
        layout: opts.layout,
        archive: opts.archive.display().to_string(),
        archive_source: &archive.manifest().source,
        seed: opts.seed,
        stride: opts.stride,
        dense_near_onset_ns: opts.dense_near_onset_ns,
        slip_state: opts.slip_state,
        spec_id: spec.id(),
        inputs: spec.input_names().into_iter().map(|n| (n, spec.input_shape(n).expect("named by the spec"))).collect(),
        values: (opts.layout == Layout::Frames)
            .then(|| [FT_INPUT, PROPRIO_INPUT].into_iter().filter(|n| spec.input_shape(n).is_some()).map(|n| (n, "raw")).collect()),
        frames,
        chunks: work.len(),
        split_specs: (!split_specs.is_empty()).then_some(split_specs),
        summary: &summary,
        split_counts,
        objects: plan.object_splits.clone(),
        poses: plan.pose_splits.clone(),
    };
    write_atomic(&opts.out.join("dataset.json"), serde_json::to_string_pretty(&info)?.as_bytes())?;
    Ok(summary)
}

/// Reads a window spec file (JSON).
pub fn load_spec(path: &Path) -> Result<WindowSpec> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    WindowSpec::from_json(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}
