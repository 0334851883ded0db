//! A window → the model's inputs, with degraded mode.
//!
//! Images arrive as `u8` pixels (window encoding version 2); this step makes
//! the `f32` tensors the model reads — `pixel / 255`, and for `tactile` the
//! raw pre-contact reference frame the window carries subtracted
//! ([`temu_schemas::window::WindowInput::values`], the same values the dataset
//! builder writes for training). A window of `f32` images
//! ([`temu_schemas::window::Window::to_f32`]) is served the same.
//!
//! A modality is **degraded** in a window when its stream is not arriving
//! while the robot's other streams are: its last timestep is masked while
//! another modality's is present, or it has fewer than half as many present
//! timesteps as the best-covered modality. (At a robot's start every
//! modality is equally short of history: nothing is degraded, the model sees
//! the masks.) A degraded modality is replaced in full by the model's dataset
//! mean with every timestep marked present — the seeds' hide-modality
//! protocol (R3 §2.1), the same imputation `temu_models.analysis.impute`
//! applies offline — and named in the prediction's `degraded`. A modality
//! with a short gap inside the window (an isolated dropped frame) is not
//! degraded: it goes in as the window masks it, as in training.
//!
//! A window whose spec id differs from the model's, or that lacks one of the
//! model's inputs or has it in another shape, is refused ([`PrepareError`]);
//! the service counts and logs it.

use temu_schemas::window::Window;

use crate::model::{ModelInfo, Prepared};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PrepareError {
    #[error("window spec {window} differs from the model's {model}")]
    SpecMismatch { window: String, model: String },
    #[error("window has no input {0}")]
    MissingInput(String),
    #[error("window input {name} has shape {found:?}, the model takes {expected:?}")]
    Shape { name: String, found: Vec<u32>, expected: Vec<usize> },
}

/// Which of these masks (one per modality, same length) count as not
/// arriving.
pub fn degraded_flags(masks: &[&[u8]]) -> Vec<bool> {
    let present: Vec<usize> = masks.iter().map(|m| m.iter().filter(|&&v| v != 0).count()).collect();
    let last: Vec<bool> = masks.iter().map(|m| m.last().is_some_and(|&v| v != 0)).collect();
    let best = present.iter().copied().max().unwrap_or(0);
    let any_last = last.iter().any(|&l| l);
    (0..masks.len()).map(|i| (any_last && !last[i]) || present[i] * 2 < best || best == 0).collect()
}

/// The model's inputs for `w`, and the degraded modalities (model order).
pub fn prepare(info: &ModelInfo, w: &Window) -> Result<(Prepared, Vec<String>), PrepareError> {
    if w.spec_id != info.spec_id {
        return Err(PrepareError::SpecMismatch { window: w.spec_id.clone(), model: info.spec_id.clone() });
    }
    let t = info.timesteps();
    let mut data = Vec::with_capacity(info.modalities.len());
    let mut masks = Vec::with_capacity(info.modalities.len());
    let mut degraded = Vec::new();
    let mut inputs = Vec::with_capacity(info.modalities.len());
    for m in &info.modalities {
        let input = w.input(m).ok_or_else(|| PrepareError::MissingInput(m.clone()))?;
        let expected = &info.input_shapes[m];
        if input.shape.len() != expected.len() || input.shape.iter().zip(expected).any(|(&a, &b)| a as usize != b) || input.mask.len() != t {
            return Err(PrepareError::Shape { name: m.clone(), found: input.shape.clone(), expected: expected.clone() });
        }
        inputs.push(input);
    }
    let flags = degraded_flags(&inputs.iter().map(|i| i.mask.as_slice()).collect::<Vec<_>>());
    for ((m, input), is_degraded) in info.modalities.iter().zip(inputs).zip(flags) {
        if is_degraded {
            let mean = &info.means[m];
            let mut d = Vec::with_capacity(mean.len() * t);
            for _ in 0..t {
                d.extend_from_slice(mean);
            }
            data.push(d);
            masks.push(vec![1.0; t]);
            degraded.push(m.clone());
        } else {
            // u8 pixels scaled by 1/255, tactile minus its raw reference frame.
            data.push(input.values());
            masks.push(input.mask.iter().map(|&m| if m != 0 { 1.0 } else { 0.0 }).collect());
        }
    }
    Ok((Prepared { data, masks }, degraded))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degraded_when_a_stream_stopped_while_others_arrive() {
        let full: &[u8] = &[1, 1, 1, 1, 1, 1, 1];
        let f = |m: &[u8]| degraded_flags(&[full, m])[1];
        assert!(!f(full));
        assert!(!f(&[1, 0, 1, 1, 1, 1, 1]), "an isolated gap is not a dead sensor");
        assert!(f(&[1, 1, 1, 1, 1, 1, 0]), "the newest timestep missing: the stream stopped");
        assert!(f(&[0, 0, 0, 1, 0, 1, 1]), "fewer than half as many present");
        assert!(!f(&[0, 0, 0, 1, 1, 1, 1]), "the stream came back and holds the window's newer half");
        assert!(f(&[0; 7]));
        // A robot's first windows: every modality short of history alike.
        let young: &[u8] = &[0, 0, 0, 0, 0, 1, 1];
        assert_eq!(degraded_flags(&[young, young]), vec![false, false]);
        assert_eq!(degraded_flags(&[young, &[0, 0, 0, 0, 0, 1, 0]]), vec![false, true]);
        assert_eq!(degraded_flags(&[&[0, 0], &[0, 0]]), vec![true, true], "nothing at all");
    }
}
