#![no_main]
//! Any bytes: decode never panics; whatever decodes re-encodes to the same bytes.
use libfuzzer_sys::fuzz_target;
use temu_schemas::wire;

fuzz_target!(|data: &[u8]| {
    let _ = wire::peek_stream(data);
    if let Ok(msg) = wire::decode(data) {
        assert_eq!(wire::encode(&msg), data, "decode is canonical");
    }
});
