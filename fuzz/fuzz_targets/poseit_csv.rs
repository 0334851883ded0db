#![no_main]
//! Any text as each kind of PoseIt CSV file, and any folder name: the
//! importer's parsers never panic (malformed rows are counted, not fatal).
use libfuzzer_sys::fuzz_target;
use temu_poseit::fuzzing::csv_file;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else { return };
    let Ok(text) = std::str::from_utf8(rest) else { return };
    let file = ["stages.csv", "label.csv", "robot.csv", "gripper.csv", "ft.csv"][usize::from(sel) % 5];
    let cols: Vec<usize> = (0..usize::from(sel >> 4)).collect();
    let (rows, _) = csv_file(file, text, &cols);
    assert!(rows <= text.lines().count());
    for line in text.lines().take(8) {
        let _ = temu_poseit::parse_time_ns(line);
        let _ = temu_poseit::parse_folder_name(line);
    }
});
