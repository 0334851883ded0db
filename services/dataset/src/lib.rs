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
//! Normalisation: if the spec has none, a first pass computes per-channel
//! mean and standard deviation of `ft` and `proprio` over the unmasked
//! timesteps of the *training* windows of the random split, and the output
//! spec (`D/spec.json`) carries them; the windows are then built with it.
//!
//! ## Output (readable with pyarrow alone)
//!
//! ```text
//! D/spec.json                       the window spec the windows were built with (embed it in the model)
//! D/dataset.json                    source archive, seed, counts, split membership, input shapes
//! D/windows/part-000000.parquet     one row per window
//! ```
//!
//! Columns: `robot` utf8, `episode` uint64, `end_ns` int64, `kind` utf8
//! (`decision` | `sliding`), `label` uint8 (1 = unstable), `object` utf8,
//! `pose` uint8, `force_level_n` float32, `slip_onset_ns` int64 (null),
//! `time_to_onset_ns` int64 (null: `slip_onset_ns - end_ns`), `phase` utf8
//! (the phase the episode is in at the window's last nanosecond, `none`
//! before the first), `oracle_p_unstable` float32 (null),
//! `split_random`, `split_objects`, `split_poses` utf8 (`train` | `val` |
//! `test`), `reference_found` bool, `dropped_non_finite` uint32, and per
//! input `<name>` fixed_size_list<float32>[prod(shape)] (row-major, shape in
//! `dataset.json` and the field metadata `temu.shape`) with
//! `<name>_mask` fixed_size_list<uint8>[T]. In numpy:
//! `t["tactile"].combine_chunks().values.to_numpy().reshape(-1, *shape)`.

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
use serde::Serialize;
use temu_archive::{Archive, MergedReader};
use temu_schemas::episodes::{EpisodeRecord, TIMED_PHASES};
use temu_schemas::keys::RobotId;
use temu_schemas::window::{Ends, Normalization, Window, WindowSpec, FT_DIM, PROPRIO_DIM};
use temu_schemas::{Phase, Stream};
use temu_sim::rng::Rng;
use temu_window::{Assembler, FrameEnds};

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

/// Runs the assembler over one robot's streams and calls `each` with every
/// anchored window, in end order, exactly when the live service would take it
/// (once the assembler is ready for its end, or at the end of the data).
///
/// With frame ends ([`temu_schemas::window::Ends::Frames`]) and `sliding`,
/// the sliding anchors are the frames themselves, found as the live
/// [`temu_window::Streamer`] finds them: each accepted frame of that stream
/// stamped at least `hop_ns` after the last one taken ends a window at its
/// stamp + 1, kept when it lies in an episode (as on the grid).
fn windows_of_robot(
    archive: &Archive,
    robot: &RobotId,
    spec: &WindowSpec,
    eps: &[EpisodeRecord],
    anchors: Vec<Anchor>,
    sliding: bool,
    stride: u32,
    dense_near_onset_ns: i64,
    mut each: impl FnMut(&Anchor, Window) -> Result<()>,
) -> Result<()> {
    let mut asm = Assembler::new(spec.clone()).context("window spec")?;
    // Ties (two episodes can't share a time on one robot) keep decision first.
    let mut pending: BTreeMap<(i64, bool), Anchor> = anchors.into_iter().map(|a| ((a.end_ns, !a.decision), a)).collect();
    let mut frames = if sliding { FrameEnds::new(spec) } else { FrameEnds::off() };
    let mut thin = Thinning::new(stride, dense_near_onset_ns);
    // Episodes by start (they do not overlap on one robot): the one a frame end lies in, by bisection.
    let mut by_start: Vec<usize> = (0..eps.len()).collect();
    by_start.sort_by_key(|&i| eps[i].start_ns);
    // Exactly the streams the assembler uses (the live service's too), so that its emission rule waits
    // for the same streams and the reference sees the same gripper history.
    let streams: Vec<Stream> = asm.used_streams().collect();
    for msg in MergedReader::new(archive, robot, &streams)? {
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
            each(&a, asm.window(a.end_ns))?;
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
        each(&a, asm.window(a.end_ns))?;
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

/// Normalisation constants from the training windows of the random split.
fn normalization(archive: &Archive, spec: &WindowSpec, plan: &Plan) -> Result<Normalization> {
    let mut stats_spec = spec.clone();
    stats_spec.images.clear();
    stats_spec.ends = Ends::Grid;
    stats_spec.normalization = None;
    let mut ft = Moments::new(FT_DIM);
    let mut pr = Moments::new(PROPRIO_DIM);
    for (robot, eps, splits) in &plan.robots {
        let anchors: Vec<Anchor> =
            anchors_for(&stats_spec, eps, false).into_iter().filter(|a| splits[a.episode].random == Split::Train).collect();
        windows_of_robot(archive, robot, &stats_spec, eps, anchors, false, 1, 0, |_, w| {
            for input in &w.inputs {
                match input.name.as_str() {
                    "ft" => ft.add(&input.values(), &input.mask, FT_DIM),
                    "proprio" => pr.add(&input.values(), &input.mask, PROPRIO_DIM),
                    _ => {}
                }
            }
            Ok(())
        })?;
    }
    let (ft_mean, ft_std) = ft.mean_std::<FT_DIM>();
    let (proprio_mean, proprio_std) = pr.mean_std::<PROPRIO_DIM>();
    Ok(Normalization { ft_mean, ft_std, proprio_mean, proprio_std })
}

/// Row builders for the windows table.
struct Rows {
    schema: SchemaRef,
    names: Vec<String>,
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
    splits: [StringBuilder; 3],
    reference: BooleanBuilder,
    non_finite: UInt32Builder,
    inputs: Vec<FixedSizeListBuilder<Float32Builder>>,
    masks: Vec<FixedSizeListBuilder<UInt8Builder>>,
    len: usize,
}

fn table_schema(spec: &WindowSpec) -> SchemaRef {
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
        Field::new("split_random", DataType::Utf8, false),
        Field::new("split_objects", DataType::Utf8, false),
        Field::new("split_poses", DataType::Utf8, false),
        Field::new("reference_found", DataType::Boolean, false),
        Field::new("dropped_non_finite", DataType::UInt32, false),
    ];
    for name in spec.input_names() {
        let shape = spec.input_shape(name).expect("named by the spec");
        let len: u32 = shape.iter().product();
        let meta = [("temu.shape".to_string(), serde_json::to_string(&shape).expect("ints"))].into_iter().collect();
        fields.push(
            Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), len as i32), false)
                .with_metadata(meta),
        );
        fields.push(Field::new(
            format!("{name}_mask"),
            DataType::FixedSizeList(Arc::new(Field::new("item", DataType::UInt8, false)), spec.timesteps as i32),
            false,
        ));
    }
    let meta = [("temu.window_spec".to_string(), spec.to_json())].into_iter().collect();
    Arc::new(Schema::new(fields).with_metadata(meta))
}

impl Rows {
    fn new(spec: &WindowSpec) -> Rows {
        let names: Vec<String> = spec.input_names().into_iter().map(String::from).collect();
        let inputs = names
            .iter()
            .map(|n| {
                let len: u32 = spec.input_shape(n).expect("named by the spec").iter().product();
                FixedSizeListBuilder::new(Float32Builder::new(), len as i32)
                    .with_field(Arc::new(Field::new("item", DataType::Float32, false)))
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
            schema: table_schema(spec),
            names,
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
            splits: [StringBuilder::new(), StringBuilder::new(), StringBuilder::new()],
            reference: BooleanBuilder::new(),
            non_finite: UInt32Builder::new(),
            inputs,
            masks,
            len: 0,
        }
    }

    fn push(&mut self, robot: &RobotId, e: &EpisodeRecord, s: &Splits, a: &Anchor, w: &Window) -> Result<()> {
        self.robot.append_value(robot.as_str());
        self.episode.append_value(e.episode);
        self.end.append_value(w.end_ns);
        self.kind.append_value(if a.decision { "decision" } else { "sliding" });
        self.label.append_value(u8::from(e.unstable == Some(true)));
        self.object.append_value(&e.object);
        self.pose.append_value(e.pose);
        self.force.append_value(e.force_level_n);
        self.onset.append_option(e.slip_onset_ns);
        self.to_onset.append_option(e.slip_onset_ns.map(|o| o - w.end_ns));
        self.phase.append_value(phase_at(e, w.end_ns - 1));
        self.oracle.append_option(e.oracle_p_unstable);
        for (b, split) in self.splits.iter_mut().zip([s.random, s.objects, s.poses]) {
            b.append_value(split.name());
        }
        self.reference.append_value(w.reference_found);
        self.non_finite.append_value(w.dropped_non_finite);
        for (i, name) in self.names.iter().enumerate() {
            let input = w.input(name).with_context(|| format!("window lacks input `{name}`"))?;
            // The model's f32 values (images: pixel/255, tactile minus its reference).
            match &input.data {
                temu_schemas::window::Tensor::F32(v) => self.inputs[i].values().append_slice(v),
                _ => self.inputs[i].values().append_slice(&input.values()),
            }
            self.inputs[i].append(true);
            self.masks[i].values().append_slice(&input.mask);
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
        ];
        for b in &mut self.splits {
            cols.push(Arc::new(b.finish()));
        }
        cols.push(Arc::new(self.reference.finish()));
        cols.push(Arc::new(self.non_finite.finish()));
        for i in 0..self.names.len() {
            cols.push(Arc::new(self.inputs[i].finish()));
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
    archive: String,
    archive_source: &'a serde_json::Value,
    seed: u64,
    /// The build's thinning of sliding windows (`--stride`, `--dense-near-onset-ms`).
    stride: u32,
    dense_near_onset_ns: i64,
    spec_id: String,
    inputs: BTreeMap<&'static str, Vec<u32>>,
    summary: &'a BuildSummary,
    split_counts: BTreeMap<String, BTreeMap<&'static str, u64>>,
    objects: BTreeMap<String, Split>,
    poses: BTreeMap<u8, Split>,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("inprogress");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Builds the dataset. `progress(done, total)` is called per episode.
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
    let mut spec = opts.spec.clone();
    if spec.normalization.is_none() {
        spec.normalization = Some(normalization(&archive, &spec, &plan)?);
    }
    let windows_dir = opts.out.join("windows");
    std::fs::create_dir_all(&windows_dir).with_context(|| format!("creating {}", windows_dir.display()))?;
    let part = windows_dir.join("part-000000.parquet");
    let temp = windows_dir.join(".part-000000.parquet.inprogress");
    let props = temu_archive::writer_properties(1, 1024)?;
    let mut rows = Rows::new(&spec);
    let mut writer = ArrowWriter::try_new(File::create(&temp)?, rows.schema.clone(), Some(props))?;
    let mut summary = BuildSummary { spec_id: spec.id(), episodes_excluded: plan.excluded, ..Default::default() };
    let mut split_counts: BTreeMap<String, BTreeMap<&'static str, u64>> = BTreeMap::new();
    let mut done = 0u64;
    for (robot, eps, splits) in &plan.robots {
        let anchors = strided(anchors_for(&spec, eps, opts.sliding), opts.stride, eps, opts.dense_near_onset_ns);
        let mut last_episode = None;
        windows_of_robot(&archive, robot, &spec, eps, anchors, opts.sliding, opts.stride, opts.dense_near_onset_ns, |a, w| {
            let e = &eps[a.episode];
            let s = &splits[a.episode];
            rows.push(robot, e, s, a, &w)?;
            summary.windows += 1;
            if a.decision {
                summary.decision_windows += 1;
                summary.episodes_labelled += 1;
                summary.unstable += u64::from(e.unstable == Some(true));
                for (rule, split) in [("random", s.random), ("objects", s.objects), ("poses", s.poses)] {
                    *split_counts.entry(rule.to_string()).or_default().entry(split.name()).or_default() += 1;
                }
            } else {
                summary.sliding_windows += 1;
            }
            if last_episode != Some(a.episode) && a.decision {
                last_episode = Some(a.episode);
                done += 1;
                progress(done, total);
            }
            if rows.len >= 256 {
                writer.write(&rows.finish()?)?;
            }
            Ok(())
        })?;
    }
    if rows.len > 0 {
        writer.write(&rows.finish()?)?;
    }
    let file = writer.into_inner()?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(&temp, &part)?;
    write_atomic(&opts.out.join("spec.json"), spec.to_json().as_bytes())?;
    let info = DatasetInfo {
        format: "temu-dataset",
        version: 1,
        archive: opts.archive.display().to_string(),
        archive_source: &archive.manifest().source,
        seed: opts.seed,
        stride: opts.stride,
        dense_near_onset_ns: opts.dense_near_onset_ns,
        spec_id: spec.id(),
        inputs: spec.input_names().into_iter().map(|n| (n, spec.input_shape(n).expect("named by the spec"))).collect(),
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
