//! A TEMU ONNX model: its metadata contract, validation and batched runs.
//!
//! The training package (`models/temu_models/export.py`) writes, in the
//! model's metadata: `temu.window_spec` (the spec JSON, with normalisation),
//! `temu.spec_id`, `temu.modalities` (model input order), `temu.input_shapes`
//! (per input, without the batch dimension), `temu.dataset_means` (per input,
//! one timestep's mean, for degraded mode), `temu.outputs`, `temu.model_name`
//! and `temu.model_version`; optionally `temu.task` (`predictive`, the
//! default, or `onset`) and `temu.alert_threshold`. Inputs are `<m>` (`[B, T, …]`, f32) and
//! `<m>_mask` (`[B, T]`, f32, 1 = present); outputs `slip_logit` (`[B]`) and
//! `probe_logits` (`[B, M]`, modality order).
//!
//! [`Model::load`] refuses a file that is not such a model — unreadable,
//! not ONNX, missing or malformed metadata, a spec whose id is not the one
//! recorded, graph inputs or outputs that disagree with the metadata — and
//! then runs it once on its own dataset means (batch 2) and refuses it unless
//! the outputs have the documented shapes and are finite. A model that
//! passes can serve.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use ort::session::Session;
use ort::value::{Tensor, ValueType};
use temu_schemas::keys::Task;
use temu_schemas::window::{fnv1a64, WindowSpec};

/// What the metadata says.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub path: PathBuf,
    pub name: String,
    pub version: String,
    /// `<name>@<version>#<fnv1a64 of the file, 16 hex>`.
    pub id: String,
    pub spec: WindowSpec,
    pub spec_id: String,
    /// Input modalities in model order (also the probe order).
    pub modalities: Vec<String>,
    /// Per modality: shape without the batch dimension (`[T, …]`).
    pub input_shapes: BTreeMap<String, Vec<usize>>,
    /// Per modality: the dataset mean of one timestep (`shape[1..]`, flat).
    pub means: BTreeMap<String, Vec<f32>>,
    /// What the model predicts (`temu.task`; absent: predictive), which
    /// fixes the keys it is served on.
    pub task: Task,
    /// The alert threshold chosen with the model (`temu.alert_threshold`),
    /// the onset policy's default.
    pub alert_threshold: Option<f32>,
}

impl ModelInfo {
    pub fn timesteps(&self) -> usize {
        self.spec.timesteps as usize
    }

    /// Floats of one timestep of modality `m`.
    pub fn step_len(&self, m: &str) -> usize {
        self.input_shapes[m][1..].iter().product()
    }
}

/// One window's inputs in model order, ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    /// Per modality (model order): `T * step_len` floats.
    pub data: Vec<Vec<f32>>,
    /// Per modality: `T` floats, 1 = present.
    pub masks: Vec<Vec<f32>>,
}

/// One window's outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub p_slip: f32,
    /// Per modality, model order.
    pub probes: Vec<f32>,
}

pub struct Model {
    pub info: ModelInfo,
    session: Session,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model").field("info", &self.info).finish_non_exhaustive()
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn build_session(env: &ort::environment::Environment, bytes: &[u8], threads: usize) -> ort::Result<Session> {
    Session::builder(env)?
        .with_intra_threads(threads)
        .map_err(ort::Error::<()>::from)?
        .with_inter_threads(1)
        .map_err(ort::Error::<()>::from)?
        .commit_from_memory(bytes)
}

fn meta_json<T: serde::de::DeserializeOwned>(md: &BTreeMap<String, String>, key: &str) -> Result<T> {
    let text = md.get(key).ok_or_else(|| anyhow!("metadata key `{key}` is missing (not a TEMU model export?)"))?;
    serde_json::from_str(text).map_err(|e| anyhow!("metadata key `{key}` is not valid: {e}"))
}

#[derive(serde::Deserialize)]
struct MeanEntry {
    shape: Vec<usize>,
    values: Vec<f32>,
}

impl Model {
    /// Loads and validates the model at `path` (see the module docs).
    pub fn load(path: &Path, threads: usize) -> Result<Model> {
        let env = crate::ortlib::init(None)?;
        Self::load_with(env, path, threads).with_context(|| format!("model {}", path.display()))
    }

    fn load_with(env: &ort::environment::Environment, path: &Path, threads: usize) -> Result<Model> {
        let bytes = std::fs::read(path).context("reading the file")?;
        if bytes.is_empty() {
            bail!("the file is empty");
        }
        let session = build_session(env, &bytes, threads.max(1)).map_err(|e| anyhow!("ONNX Runtime refused it: {e}"))?;
        let md = {
            let meta = session.metadata().map_err(|e| anyhow!("reading metadata: {e}"))?;
            let keys = meta.custom_keys().map_err(|e| anyhow!("reading metadata: {e}"))?;
            keys.into_iter().filter_map(|k| meta.custom(&k).map(|v| (k, v))).collect::<BTreeMap<_, _>>()
        };
        let spec_text = md.get("temu.window_spec").ok_or_else(|| anyhow!("metadata key `temu.window_spec` is missing (not a TEMU model export?)"))?;
        let spec = WindowSpec::from_json(spec_text).map_err(|e| anyhow!("its window spec: {e}"))?;
        spec.validate().map_err(|e| anyhow!("its window spec: {e}"))?;
        let spec_id = md.get("temu.spec_id").cloned().ok_or_else(|| anyhow!("metadata key `temu.spec_id` is missing"))?;
        if spec.id() != spec_id {
            bail!("its window spec has id {} but the metadata records {spec_id}", spec.id());
        }
        let modalities: Vec<String> = meta_json(&md, "temu.modalities")?;
        if modalities.is_empty() {
            bail!("metadata `temu.modalities` is empty");
        }
        let input_shapes: BTreeMap<String, Vec<usize>> = meta_json(&md, "temu.input_shapes")?;
        let raw_means: BTreeMap<String, MeanEntry> = meta_json(&md, "temu.dataset_means")?;
        let t = spec.timesteps as usize;
        let mut means = BTreeMap::new();
        for m in &modalities {
            let shape = input_shapes.get(m).ok_or_else(|| anyhow!("`temu.input_shapes` has no entry for modality {m}"))?;
            let want = spec.input_shape(m).map(|s| s.into_iter().map(|d| d as usize).collect::<Vec<_>>());
            if want.as_deref() != Some(shape.as_slice()) {
                bail!("input {m}: metadata shape {shape:?} differs from its window spec's {want:?}");
            }
            let mean = raw_means.get(m).ok_or_else(|| anyhow!("`temu.dataset_means` has no entry for modality {m}"))?;
            if mean.shape != shape[1..] || mean.values.len() != shape[1..].iter().product::<usize>() {
                bail!("dataset mean of {m}: shape {:?} with {} values, expected {:?}", mean.shape, mean.values.len(), &shape[1..]);
            }
            if mean.values.iter().any(|v| !v.is_finite()) {
                bail!("dataset mean of {m} is not finite");
            }
            means.insert(m.clone(), mean.values.clone());
        }
        // The graph must take exactly what the metadata says.
        let mut expected: BTreeMap<String, Vec<i64>> = BTreeMap::new();
        for m in &modalities {
            let mut s = vec![-1i64];
            s.extend(input_shapes[m].iter().map(|&d| d as i64));
            expected.insert(m.clone(), s);
            expected.insert(format!("{m}_mask"), vec![-1, t as i64]);
        }
        let mut seen = BTreeMap::new();
        for input in session.inputs() {
            let ValueType::Tensor { ty, shape, .. } = input.dtype() else {
                bail!("graph input {} is not a tensor", input.name());
            };
            if *ty != ort::value::TensorElementType::Float32 {
                bail!("graph input {} is {ty:?}, expected f32", input.name());
            }
            let dims: Vec<i64> = shape.iter().copied().collect();
            seen.insert(input.name().to_owned(), dims);
        }
        if seen.keys().collect::<Vec<_>>() != expected.keys().collect::<Vec<_>>() {
            bail!("graph inputs {:?} differ from the metadata's {:?}", seen.keys().collect::<Vec<_>>(), expected.keys().collect::<Vec<_>>());
        }
        for (name, want) in &expected {
            let got = &seen[name];
            let ok = got.len() == want.len() && got.iter().zip(want).skip(1).all(|(g, w)| g == w);
            if !ok {
                bail!("graph input {name} has shape {got:?}, the metadata says {want:?}");
            }
        }
        for out in ["slip_logit", "probe_logits"] {
            if !session.outputs().iter().any(|o| o.name() == out) {
                bail!("graph has no output `{out}`");
            }
        }
        let name = md.get("temu.model_name").cloned().unwrap_or_else(|| "unnamed".into());
        let version = md.get("temu.model_version").cloned().unwrap_or_else(|| "0".into());
        let id = format!("{name}@{version}#{:016x}", fnv1a64(&bytes));
        let task = match md.get("temu.task") {
            None => Task::Predictive,
            Some(t) => Task::from_name(t).ok_or_else(|| anyhow!("metadata `temu.task` is {t:?}, expected predictive or onset"))?,
        };
        let alert_threshold = match md.get("temu.alert_threshold") {
            None => None,
            Some(t) => match t.trim().parse::<f32>() {
                Ok(v) if v > 0.0 && v < 1.0 => Some(v),
                _ => bail!("metadata `temu.alert_threshold` is {t:?}, expected a number in (0, 1)"),
            },
        };
        let info = ModelInfo {
            path: path.to_path_buf(),
            name,
            version,
            id,
            spec,
            spec_id,
            modalities,
            input_shapes,
            means,
            task,
            alert_threshold,
        };
        let mut model = Model { info, session };
        // A dry run on the model's own means.
        let probe = model.mean_input();
        let outs = model.run(&[&probe, &probe]).context("dry run on its dataset means")?;
        for o in &outs {
            if !o.p_slip.is_finite() || o.probes.iter().any(|p| !p.is_finite()) {
                bail!("dry run on its dataset means gave non-finite outputs");
            }
        }
        if (outs[0].p_slip - outs[1].p_slip).abs() > 1e-5 {
            bail!("dry run: two identical windows in one batch gave different outputs");
        }
        Ok(model)
    }

    /// Every modality replaced by its dataset mean (all present).
    pub fn mean_input(&self) -> Prepared {
        let t = self.info.timesteps();
        let mut data = Vec::new();
        let mut masks = Vec::new();
        for m in &self.info.modalities {
            let mean = &self.info.means[m];
            let mut d = Vec::with_capacity(mean.len() * t);
            for _ in 0..t {
                d.extend_from_slice(mean);
            }
            data.push(d);
            masks.push(vec![1.0; t]);
        }
        Prepared { data, masks }
    }

    /// Runs one batch (any size ≥ 1; the model has a dynamic batch dimension).
    pub fn run(&mut self, batch: &[&Prepared]) -> Result<Vec<Output>> {
        let b = batch.len();
        if b == 0 {
            return Ok(Vec::new());
        }
        let t = self.info.timesteps();
        let nm = self.info.modalities.len();
        let mut inputs: Vec<(String, ort::value::DynValue)> = Vec::with_capacity(2 * nm);
        for (i, m) in self.info.modalities.iter().enumerate() {
            let shape = &self.info.input_shapes[m];
            let per = shape.iter().product::<usize>();
            let mut data = Vec::with_capacity(b * per);
            let mut mask = Vec::with_capacity(b * t);
            for p in batch {
                if p.data.len() != nm || p.data[i].len() != per || p.masks[i].len() != t {
                    bail!("input {m}: a prepared window has the wrong length");
                }
                data.extend_from_slice(&p.data[i]);
                mask.extend_from_slice(&p.masks[i]);
            }
            let mut full = vec![b];
            full.extend_from_slice(shape);
            let x = Tensor::from_array((full, data)).map_err(|e| anyhow!("input {m}: {e}"))?;
            let k = Tensor::from_array((vec![b, t], mask)).map_err(|e| anyhow!("input {m}_mask: {e}"))?;
            inputs.push((m.clone(), x.into_dyn()));
            inputs.push((format!("{m}_mask"), k.into_dyn()));
        }
        let outputs = self.session.run(inputs).map_err(|e| anyhow!("ONNX Runtime run failed: {e}"))?;
        let (_, slip) = outputs["slip_logit"].try_extract_tensor::<f32>().map_err(|e| anyhow!("output slip_logit: {e}"))?;
        let (_, probes) = outputs["probe_logits"].try_extract_tensor::<f32>().map_err(|e| anyhow!("output probe_logits: {e}"))?;
        if slip.len() != b || probes.len() != b * nm {
            bail!("outputs have {} slip logits and {} probe logits for a batch of {b} and {nm} modalities", slip.len(), probes.len());
        }
        Ok((0..b)
            .map(|i| Output { p_slip: sigmoid(slip[i]), probes: probes[i * nm..(i + 1) * nm].iter().map(|&x| sigmoid(x)).collect() })
            .collect())
    }
}
