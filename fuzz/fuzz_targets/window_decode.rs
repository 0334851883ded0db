#![no_main]
//! Any bytes: the window decoder never panics; what decodes re-encodes to
//! a window that decodes to itself, and its model values (u8 pixels scaled,
//! the tactile reference subtracted) never panic either.
use libfuzzer_sys::fuzz_target;
use temu_schemas::window::{decode_window, encode_window};

fuzz_target!(|data: &[u8]| {
    if let Ok(w) = decode_window(data) {
        let again = decode_window(&encode_window(&w)).expect("a re-encoded window decodes");
        assert_eq!(again.end_ns, w.end_ns);
        assert_eq!(again.spec_id, w.spec_id);
        assert_eq!(again.inputs.len(), w.inputs.len());
        for (a, b) in again.inputs.iter().zip(&w.inputs) {
            assert_eq!((&a.name, &a.shape, &a.mask, &a.reference), (&b.name, &b.shape, &b.mask, &b.reference));
            assert_eq!(a.data.dtype(), b.data.dtype());
            assert!(a.values().iter().zip(&b.values()).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
});
