#![no_main]
//! Any bytes: decode never panics; whatever decodes re-encodes to the same bytes; the recorder's
//! cheap `check` accepts exactly what decode accepts, with the same error.
use libfuzzer_sys::fuzz_target;
use temu_schemas::wire;

fuzz_target!(|data: &[u8]| {
    let _ = wire::peek_stream(data);
    let decoded = wire::decode(data);
    assert_eq!(wire::check(data), decoded.as_ref().map(|m| (m.stream(), *m.header())).map_err(|e| e.clone()));
    if let Ok(msg) = decoded {
        assert_eq!(wire::encode(&msg), data, "decode is canonical");
    }
});
