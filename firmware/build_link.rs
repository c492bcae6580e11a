//! How both freestanding images link on x86_64 Linux (included by
//! `build.rs` and `float-image/build.rs`): no C runtime, no libc, a static
//! non-PIE executable entered at our `_start`.
pub fn freestanding_linux() {
    for arg in ["-nostartfiles", "-nostdlib", "-static", "-no-pie", "-Wl,--gc-sections", "-Wl,--build-id=none"] {
        println!("cargo:rustc-link-arg-bins={arg}");
    }
}
