//! `cfg(handcount_dsp)` on ARMv7E-M targets (`thumbv7em-*`: Cortex-M4 and
//! M7, which all have the DSP extension), where `Kernels::Dsp` and
//! `kernels::dsp` are built. Stable Rust does not expose the unstable
//! `target_feature = "dsp"` to `cfg`, so the target's name stands in; a
//! build that enables the feature and can see it gets the kernels too.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(handcount_dsp)");
    let target = std::env::var("TARGET").unwrap_or_default();
    let features = std::env::var("CARGO_CFG_TARGET_FEATURE").unwrap_or_default();
    if target.starts_with("thumbv7em") || features.split(',').any(|f| f == "dsp") {
        println!("cargo:rustc-cfg=handcount_dsp");
    }
}
