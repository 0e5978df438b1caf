//! Finding and loading the ONNX Runtime shared library (ort's `load-dynamic`).
//!
//! The library comes from the PyPI `onnxruntime` wheel (`onnxruntime/capi/
//! libonnxruntime.so.<version>`), which `scripts/setup` installs into the project's
//! `.venv`. Search order (first hit wins):
//!
//! 1. `ORT_DYLIB_PATH`: the library file itself, or a directory holding it;
//! 2. the project's `.venv`: `.venv/lib/python3*/site-packages/onnxruntime/capi/` under
//!    the current directory and each of its ancestors, then under each ancestor of the
//!    running executable (so `target/release/rover` finds the checkout's `.venv`);
//! 3. `python3 -c 'import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))'`
//!    and its `capi/`.
//!
//! The library is loaded once per process and one ort [`Environment`] is built from it
//! ([`environment`]); ort requires ONNX Runtime >= 1.22 (`api-22`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;

use super::PolicyError;

/// The fix printed with every runtime error.
pub const HOW_TO_FIX: &str = "install it with `scripts/setup` (pip install onnxruntime==1.31.1 into the \
project's .venv), or point ORT_DYLIB_PATH at libonnxruntime.so.<version>";

/// The library file in an `onnxruntime/capi` directory: `libonnxruntime.so.<version>`
/// (highest name first), else `libonnxruntime.so`.
pub fn library_in(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so.") || n == "libonnxruntime.so")
        })
        .filter(|p| p.is_file())
        .collect();
    found.sort();
    found.pop()
}

/// `onnxruntime/capi` directories of a `.venv` (any `python3*`).
fn venv_capi_dirs(venv: &Path) -> Vec<PathBuf> {
    let lib = venv.join("lib");
    let Ok(entries) = std::fs::read_dir(&lib) else {
        return Vec::new();
    };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("python3"))
        })
        .map(|p| p.join("site-packages").join("onnxruntime").join("capi"))
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    dirs
}

/// Searches for the library (see the module docs). Returns the path and the places
/// searched (for the error message).
pub fn find_library() -> Result<PathBuf, PolicyError> {
    let mut searched = Vec::new();
    if let Some(v) = std::env::var_os("ORT_DYLIB_PATH").filter(|v| !v.is_empty()) {
        let p = PathBuf::from(v);
        if p.is_file() {
            return Ok(p);
        }
        if let Some(l) = p.is_dir().then(|| library_in(&p)).flatten() {
            return Ok(l);
        }
        return Err(PolicyError::Runtime(format!(
            "ORT_DYLIB_PATH={} is neither the ONNX Runtime library nor a directory holding \
             libonnxruntime.so.*; {HOW_TO_FIX}",
            p.display()
        )));
    }
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().map(Path::to_path_buf));
    }
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    for root in &roots {
        let venv = root.join(".venv");
        if venv.is_dir() {
            for capi in venv_capi_dirs(&venv) {
                if let Some(l) = library_in(&capi) {
                    return Ok(l);
                }
            }
            searched.push(venv.display().to_string());
        }
    }
    match std::process::Command::new("python3")
        .args([
            "-c",
            "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .output()
    {
        Ok(out) if out.status.success() => {
            let dir = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
            if let Some(l) = library_in(&dir.join("capi")) {
                return Ok(l);
            }
            searched.push(format!("{}/capi (python3)", dir.display()));
        }
        _ => searched.push("python3 (no onnxruntime module)".into()),
    }
    Err(PolicyError::Runtime(format!(
        "ONNX Runtime library (onnxruntime/capi/libonnxruntime.so.*) not found; searched \
         ORT_DYLIB_PATH (unset), {}; {HOW_TO_FIX}",
        if searched.is_empty() {
            "no .venv in the current directory's or the executable's ancestors".to_string()
        } else {
            searched.join(", ")
        }
    )))
}

static ENVIRONMENT: OnceLock<Result<(Environment, PathBuf), String>> = OnceLock::new();

/// The process's ort environment, loading the library on first use.
pub fn environment() -> Result<&'static Environment, PolicyError> {
    let r = ENVIRONMENT.get_or_init(|| {
        let path = find_library().map_err(|e| e.to_string())?;
        let builder = ort::init_from(&path).map_err(|e| {
            format!(
                "ONNX Runtime at {} cannot be used (ort 2.0.0-rc.15 needs ONNX Runtime >= \
                 1.22): {e}; {HOW_TO_FIX}",
                path.display()
            )
        })?;
        let env = builder
            .with_name("rover-policy")
            .build()
            .map_err(|e| format!("ONNX Runtime environment: {e}; {HOW_TO_FIX}"))?;
        Ok((env, path))
    });
    match r {
        Ok((env, _)) => Ok(env),
        Err(e) => Err(PolicyError::Runtime(e.clone())),
    }
}

/// The library the environment was loaded from (after a successful [`environment`]).
pub fn loaded_library() -> Option<&'static Path> {
    ENVIRONMENT
        .get()
        .and_then(|r| r.as_ref().ok())
        .map(|(_, p)| p.as_path())
}
