//! Link the freestanding Linux image: no C runtime, no libc, a static non-PIE
//! executable whose entry point is our `_start`; and tell the image which
//! model blob to embed (`HANDCOUNT_FIRMWARE_MODEL`, default the sphere model),
//! with its weights packed for the x86 SIMD kernels by the core's packer
//! (`forward::pack_weights`), so the image's plan reads them from flash.
use handcount_core::blob::Model;
use handcount_core::forward::{MAX_CLASSES, MAX_VIEW_SIDE, pack_weights, packed_len};
use std::path::PathBuf;

#[path = "build_link.rs"]
mod link;

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("..");
    let model = link::model_file("HANDCOUNT_FIRMWARE_MODEL", root.join("models/sphere.hcm"));
    let model = model.canonicalize().unwrap_or(model);
    println!("cargo:rerun-if-changed={}", model.display());
    println!("cargo:rustc-env=HANDCOUNT_FIRMWARE_MODEL_PATH={}", model.display());
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    // A blob that does not parse packs to nothing: the image refuses it at
    // run time (exit 2), as it would any bad blob. Other targets have no
    // packed kernels.
    let bytes = std::fs::read(&model).unwrap_or_default();
    let packed = match Model::parse(&bytes, MAX_VIEW_SIDE, MAX_CLASSES) {
        Ok(m) if arch == "x86_64" => {
            let mut v = vec![0u8; packed_len(&m)];
            pack_weights(&m, &mut v).map(|_| v).unwrap_or_default()
        }
        _ => Vec::new(),
    };
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("packed-weights.bin");
    std::fs::write(&out, packed).unwrap();
    println!("cargo:rustc-env=HANDCOUNT_FIRMWARE_PACKED_PATH={}", out.display());
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if arch == "x86_64" && os == "linux" {
        link::freestanding_linux();
        // defmt's linker script (from the defmt crate's build output, on the
        // search path) places the interned format strings in the non-loaded
        // `.defmt` section the decoder reads.
        // defmt.x is a bare SECTIONS script meant to sit beside a board's
        // memory layout; on Linux it would replace the default layout (the
        // image then crashes), so firmware/defmt-linux.x is a copy of it with
        // INSERT AFTER .comment, which keeps the rest of the layout.
        if std::env::var_os("CARGO_FEATURE_DEFMT").is_some() {
            let script = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("defmt-linux.x");
            println!("cargo:rerun-if-changed={}", script.display());
            println!("cargo:rustc-link-arg-bins=-T{}", script.display());
            // defmt keeps only errors unless told otherwise; the image logs events at info.
            if std::env::var_os("DEFMT_LOG").is_none() {
                println!("cargo:rustc-env=DEFMT_LOG=info");
            }
        }
    }
}
