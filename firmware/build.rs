//! Link the freestanding Linux image: no C runtime, no libc, a static non-PIE
//! executable whose entry point is our `_start`; and hand the image the model
//! blob to embed (`HANDCOUNT_FIRMWARE_MODEL`, default the sphere model). For
//! x86_64 the blob is stored packed for the SIMD kernels first, by the core
//! (`blob::pack_blob`): the one copy of the weights in the image, which the
//! portable kernels read too. Other targets embed the file as it is (their
//! portable kernels read the blob's own order fastest).
use handcount_core::blob::{Model, pack_blob, packed_blob_len};
use handcount_core::forward::{ARENA_LEN, Kernels, MAX_CLASSES, MAX_VIEW_SIDE, Plan};
use std::path::PathBuf;

#[path = "build_link.rs"]
mod link;

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("..");
    let model = link::model_file("HANDCOUNT_FIRMWARE_MODEL", &root, root.join("models/sphere.hcm"));
    let model = model.canonicalize().unwrap_or(model);
    println!("cargo:rerun-if-changed={}", model.display());
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    // A file that is not there is refused here, by name; a blob that does
    // not parse is embedded as it is: the image refuses it at run time
    // (exit 2), as it would any bad blob.
    let bytes = std::fs::read(&model)
        .unwrap_or_else(|e| panic!("HANDCOUNT_FIRMWARE_MODEL: cannot read the blob {}: {e}", model.display()));
    let parsed = Model::parse(&bytes, MAX_VIEW_SIDE, MAX_CLASSES);
    // The arena: what the board's kernels (portable, DSP: the same plan)
    // need for this blob; the x86 image keeps the full arena for its SIMD
    // kernels; a blob that does not plan gets the full arena too.
    let arena = match &parsed {
        Ok(m) if arch != "x86_64" => Plan::new(m, Kernels::Portable, &[]).map_or(ARENA_LEN, |p| p.arena_len()),
        _ => ARENA_LEN,
    };
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    std::fs::write(
        out_dir.join("arena.rs"),
        format!("/// Bytes of the image's arena (build.rs).\nconst ARENA_BYTES: usize = {arena};\n"),
    )
    .unwrap();
    let blob = match parsed {
        Ok(m) if arch == "x86_64" => {
            let mut v = vec![0u8; packed_blob_len(&m)];
            pack_blob(&m, &mut v).map(|_| v).unwrap_or(bytes)
        }
        _ => bytes,
    };
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("model.hcm");
    std::fs::write(&out, blob).unwrap();
    println!("cargo:rustc-env=HANDCOUNT_FIRMWARE_BLOB_PATH={}", out.display());
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if arch == "arm" {
        board_link(&root);
    }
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

/// The Arm board image: the board's memory map (`HANDCOUNT_BOARD`, default
/// `an386`: `firmware/boards/<board>/memory.x`) on the linker's search path
/// for cortex-m-rt's `link.x`, and defmt's `defmt.x`.
fn board_link(root: &std::path::Path) {
    println!("cargo:rerun-if-env-changed=HANDCOUNT_BOARD");
    let board = std::env::var("HANDCOUNT_BOARD").unwrap_or_else(|_| "an386".into());
    let map = root.join("firmware/boards").join(&board).join("memory.x");
    println!("cargo:rerun-if-changed={}", map.display());
    let Ok(text) = std::fs::read(&map) else {
        panic!("HANDCOUNT_BOARD={board}: no memory map at {} (boards: an386, an500)", map.display());
    };
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    std::fs::write(out.join("memory.x"), text).unwrap();
    println!("cargo:rustc-link-search={}", out.display());
    for script in ["-Tlink.x", "-Tdefmt.x"] {
        println!("cargo:rustc-link-arg-bins={script}");
    }
    if std::env::var_os("DEFMT_LOG").is_none() {
        println!("cargo:rustc-env=DEFMT_LOG=info");
    }
}
