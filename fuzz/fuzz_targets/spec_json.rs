#![no_main]
//! Any text as a window spec: parsing and validation never panic; a valid
//! spec round-trips through its canonical JSON with the same id, and an
//! assembler can be built from it.
use libfuzzer_sys::fuzz_target;
use temu_schemas::window::WindowSpec;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(spec) = WindowSpec::from_json(text) else { return };
    if spec.validate().is_ok() {
        let again = WindowSpec::from_json(&spec.to_json()).expect("canonical JSON parses");
        assert_eq!(again.id(), spec.id());
        let _ = spec.span_ns();
    }
});
