#![no_main]
//! Any text as each long-running service's TOML config (window, record,
//! infer, ingest — with its ROS 2 topic map — and the Zenoh block they
//! share): parsing, validation and the map check never panic.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(c) = toml::from_str::<temu_windower::WindowerConfig>(text) {
        let _ = c.validate();
        let _ = c.zenoh.to_zenoh();
    }
    if let Ok(c) = toml::from_str::<temu_recorder::RecorderConfig>(text) {
        let _ = c.validate();
    }
    if let Ok(c) = toml::from_str::<temu_infer::InferConfig>(text) {
        let _ = c.validate();
    }
    if let Ok(c) = toml::from_str::<temu_ingest::IngestConfig>(text) {
        let _ = c.validate();
    }
    if let Ok(m) = toml::from_str::<temu_ros2::map::TopicMap>(text) {
        let _ = m.check();
    }
});
