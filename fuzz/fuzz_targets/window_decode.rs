#![no_main]
//! Any bytes: the window decoder never panics; what decodes re-encodes to
//! a window that decodes to itself.
use libfuzzer_sys::fuzz_target;
use temu_schemas::window::{decode_window, encode_window};

fuzz_target!(|data: &[u8]| {
    if let Ok(w) = decode_window(data) {
        let again = decode_window(&encode_window(&w)).expect("a re-encoded window decodes");
        assert_eq!(again.end_ns, w.end_ns);
        assert_eq!(again.spec_id, w.spec_id);
        assert_eq!(again.inputs.len(), w.inputs.len());
        for (a, b) in again.inputs.iter().zip(&w.inputs) {
            assert_eq!((&a.name, &a.shape, &a.mask), (&b.name, &b.shape, &b.mask));
            assert!(a.data.iter().zip(&b.data).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }
});
