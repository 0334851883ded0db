//! Windows as u8 (encoding version 2) serve the same predictions as the same
//! windows in f32, with both shipped models in real ONNX Runtime: the
//! windows of a simulated episode (the windowing core, as the service makes
//! them) go through the wire encoding in both forms, the inference service's
//! preparation step and the model; the u8 form is the smaller.
//!
//! The f32 form is `Window::to_f32` of the u8 one, so equal model inputs are
//! what the encoding promises, not an independent check of the pixels: what
//! can fail here is the wire (u8 data, the reference frame, their decode), the
//! preparation step's handling of either form, and the sizes. That the u8
//! pixels are the frames the model was trained on is `windows_skew.rs`'s
//! (builder = service) and the window crate's property tests'.

use temu_infer::model::Model;
use temu_schemas::window::{decode_window, encode_window, DType, Window};

/// About `most` windows spread over all the windowing core makes of an
/// unstable episode (so that the tactile reference is found and subtracted in
/// many of them).
fn windows(spec: &temu_schemas::window::WindowSpec, most: usize) -> Vec<Window> {
    let sim = temu_sim::Simulator::new(temu_sim::SimConfig::default(), 4, 0).unwrap();
    let ep = sim.plans().take(20).map(|p| sim.generate(&p)).find(|e| e.record.unstable == Some(true)).expect("an unstable episode in 20");
    let mut st = temu_window::Streamer::new(spec.clone()).unwrap();
    let mut out = Vec::new();
    for m in &ep.messages {
        st.push(m, &mut out);
    }
    st.flush(&mut out);
    let step = (out.len() / most).max(1);
    out.into_iter().step_by(step).take(most).collect()
}

fn check(model_path: &std::path::Path) {
    let mut model = Model::load(model_path, 1).unwrap();
    let ws = windows(&model.info.spec, 40);
    assert!(ws.len() >= 20, "{} windows", ws.len());
    let (mut with_reference, mut max_dp) = (0, 0.0f32);
    for w in &ws {
        let u8_bytes = encode_window(w);
        let f32_bytes = encode_window(&w.to_f32());
        let (a, b) = (decode_window(&u8_bytes).unwrap(), decode_window(&f32_bytes).unwrap());
        assert_eq!(&a, w, "the u8 window round-trips");
        for i in &a.inputs {
            assert_eq!(i.data.dtype() == DType::U8, model.info.spec.images.contains_key(&i.name), "{}", i.name);
        }
        assert!(b.inputs.iter().all(|i| i.data.dtype() == DType::F32));
        assert!(u8_bytes.len() * 3 < f32_bytes.len(), "u8 {} B vs f32 {} B", u8_bytes.len(), f32_bytes.len());
        with_reference += usize::from(a.input("tactile").is_some_and(|t| t.reference.is_some()));
        let (pa, da) = temu_infer::prepare::prepare(&model.info, &a).unwrap();
        let (pb, db) = temu_infer::prepare::prepare(&model.info, &b).unwrap();
        assert_eq!(da, db, "same degraded modalities");
        // The preparation step makes the same model inputs, bit for bit.
        for (x, y) in pa.data.iter().zip(&pb.data) {
            assert!(x.iter().map(|v| v.to_bits()).eq(y.iter().map(|v| v.to_bits())), "prepared inputs differ at {}", w.end_ns);
        }
        let (oa, ob) = (model.run(&[&pa]).unwrap(), model.run(&[&pb]).unwrap());
        let dp = (oa[0].p_slip - ob[0].p_slip).abs();
        max_dp = max_dp.max(dp);
        assert!(dp < 1e-4, "|Δp| = {dp} at {}", w.end_ns);
    }
    assert!(with_reference * 2 >= ws.len(), "only {with_reference} of {} windows carry a tactile reference", ws.len());
    println!("{}: {} windows, {with_reference} with a tactile reference, max |Δp| {max_dp}", model_path.display(), ws.len());
}

#[test]
fn u8_windows_serve_the_predictions_of_f32_windows_with_the_default_model() {
    check(&temu_tests::procs::default_model());
}

#[test]
fn u8_windows_serve_the_predictions_of_f32_windows_with_the_onset_model() {
    check(&temu_tests::procs::onset_model());
}
