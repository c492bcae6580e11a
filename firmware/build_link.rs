//! What both freestanding images' build scripts share (included by
//! `build.rs` and `float-image/build.rs`): how they link on x86_64 Linux,
//! and how they choose the model file they embed.
use std::path::PathBuf;

/// Link the image: no C runtime, no libc, a static non-PIE executable
/// entered at our `_start`.
pub fn freestanding_linux() {
    for arg in ["-nostartfiles", "-nostdlib", "-static", "-no-pie", "-Wl,--gc-sections", "-Wl,--build-id=none"] {
        println!("cargo:rustc-link-arg-bins={arg}");
    }
}

/// The model file to embed: the path in the environment variable `var` if
/// set (a relative one is taken from the repository root `root`, since
/// cargo runs build scripts in the package's folder), else `default`; the
/// build reruns when `var` changes.
pub fn model_file(var: &str, root: &std::path::Path, default: PathBuf) -> PathBuf {
    println!("cargo:rerun-if-env-changed={var}");
    std::env::var_os(var).map(|p| root.join(p)).unwrap_or(default)
}
