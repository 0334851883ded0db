#![no_main]
//! Any string: key parsing never panics; a parsed key rebuilds to itself.
use libfuzzer_sys::fuzz_target;
use temu_schemas::keys;

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = std::str::from_utf8(data) {
        if let Ok((robot, topic)) = keys::parse(s) {
            assert_eq!(keys::key(&robot, topic), s);
        }
        let _ = keys::parse_liveliness(s);
    }
});
