//! Finding and loading the ONNX Runtime shared library (`load-dynamic`).
//!
//! The library is not linked at build time: `make` installs the
//! `onnxruntime==1.31.1` wheel into the project's `.venv` and copies
//! `libonnxruntime.so.1.31.1` beside the binaries. [`locate`] looks, in
//! order, at:
//!
//! 1. the path given explicitly (`--ort-lib` / `ort_library` in the config);
//! 2. `$ORT_DYLIB_PATH`;
//! 3. `libonnxruntime.so.1.31*` beside the running executable;
//! 4. the `onnxruntime/capi/` folder of any `.venv/lib/python3*/site-packages`
//!    in the current directory or one of its parents;
//!
//! and [`init`] loads the first found, refusing a library older than the
//! 1.31 API this build needs with a clear error (never a panic). One ONNX
//! Runtime environment per process: [`init`] is idempotent.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};

/// The library version the project pins (the `onnxruntime` wheel's).
pub const ORT_VERSION: &str = "1.31.1";
/// File-name prefix of acceptable libraries.
pub const LIB_PREFIX: &str = "libonnxruntime.so.1.31";

static ENV: OnceLock<(PathBuf, ort::environment::Environment)> = OnceLock::new();

fn versioned_in(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(LIB_PREFIX)))
        .collect();
    found.sort();
    found.pop()
}

fn in_venvs(start: &Path) -> Option<PathBuf> {
    for dir in start.ancestors() {
        let lib = dir.join(".venv").join("lib");
        let Ok(entries) = std::fs::read_dir(&lib) else { continue };
        for e in entries.filter_map(|e| e.ok()) {
            let capi = e.path().join("site-packages").join("onnxruntime").join("capi");
            if let Some(p) = versioned_in(&capi) {
                return Some(p);
            }
        }
    }
    None
}

/// Where the library is, and every place looked at (for the error message).
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf> {
    let mut looked = Vec::new();
    if let Some(p) = explicit {
        if p.is_file() {
            return Ok(p.to_path_buf());
        }
        bail!("ONNX Runtime library {} (given explicitly) does not exist", p.display());
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        bail!("ONNX Runtime library {} (from $ORT_DYLIB_PATH) does not exist", p.display());
    }
    if let Some(dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf)) {
        if let Some(p) = versioned_in(&dir) {
            return Ok(p);
        }
        looked.push(format!("{}/{LIB_PREFIX}*", dir.display()));
    }
    if let Ok(cwd) = std::env::current_dir() {
        if let Some(p) = in_venvs(&cwd) {
            return Ok(p);
        }
        looked.push(format!("{}/(..)/.venv/lib/python3*/site-packages/onnxruntime/capi/", cwd.display()));
    }
    Err(anyhow!(
        "ONNX Runtime {ORT_VERSION} not found (looked at {}); run `make venv` (installs the pinned onnxruntime wheel), \
         or pass --ort-lib /path/to/libonnxruntime.so.{ORT_VERSION}",
        looked.join(", ")
    ))
}

/// Loads ONNX Runtime (once per process) and returns its environment.
pub fn init(explicit: Option<&Path>) -> Result<&'static ort::environment::Environment> {
    if let Some((_, env)) = ENV.get() {
        return Ok(env);
    }
    let path = locate(explicit)?;
    let env = build_env(&path).map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("loading ONNX Runtime from {}", path.display()))?;
    let _ = ENV.set((path, env));
    Ok(&ENV.get().expect("set above").1)
}

/// The path of the loaded library, once [`init`] succeeded.
pub fn loaded_path() -> Option<&'static Path> {
    ENV.get().map(|(p, _)| p.as_path())
}

fn build_env(path: &Path) -> std::result::Result<ort::environment::Environment, String> {
    let builder = ort::init_from(path).map_err(|e| e.to_string())?;
    builder.with_name("temu").build().map_err(|e| e.to_string())
}
