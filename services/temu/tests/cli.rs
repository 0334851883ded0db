//! The CLI surface a user types.

use std::process::Command;

fn temu(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_temu")).args(args).output().unwrap()
}

#[test]
fn version_and_subcommands_are_documented() {
    let o = temu(&["--version"]);
    assert!(o.status.success());
    assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), format!("temu {}", env!("CARGO_PKG_VERSION")));
    let help = String::from_utf8_lossy(&temu(&["--help"]).stdout).into_owned();
    for sub in ["sim", "archive", "bench"] {
        assert!(help.contains(sub), "`temu --help` lists `{sub}`:\n{help}");
    }
    let sim = String::from_utf8_lossy(&temu(&["sim", "--help"]).stdout).into_owned();
    for flag in ["--episodes", "--seed", "--out", "--robots", "--config"] {
        assert!(sim.contains(flag), "`temu sim --help` documents {flag}");
    }
}

#[test]
fn missing_required_flags_fail_with_usage() {
    let o = temu(&["sim", "--episodes", "1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--out"));
}
