//! Link as the int8 image links (../build_link.rs), and embed the float
//! model (`HANDCOUNT_FIRMWARE_FLOAT_MODEL`, default the sphere model's
//! `model.bpk`) with the network settings its metadata holds, as
//! `OUT_DIR/float_model.rs`.
use std::path::PathBuf;

#[path = "../build_link.rs"]
mod link;

/// The metadata key, from handcount-net's own source (a build script cannot
/// take the crate without Burn).
#[path = "../../net/src/metadata_key.rs"]
#[allow(dead_code)]
mod key;

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("../..");
    let model = link::model_file("HANDCOUNT_FIRMWARE_FLOAT_MODEL", &root, root.join("models/sphere/model.bpk"));
    let model = model.canonicalize().unwrap_or_else(|e| panic!("{}: {e}", model.display()));
    println!("cargo:rerun-if-changed={}", model.display());
    // The network's settings travel in the burnpack's metadata (the host's
    // `handcount_net::model_file::save`, under its key), as NetConfig's JSON.
    let bytes = std::fs::read(&model).unwrap_or_else(|e| panic!("{}: {e}", model.display()));
    let pack = burn_pack::Reader::from_bytes(burn_pack::Bytes::from_bytes_vec(bytes))
        .unwrap_or_else(|e| panic!("{}: {e:?}", model.display()));
    let net = pack.metadata().get(key::NET_CONFIG_KEY).unwrap_or_else(|| {
        panic!("{}: names no network settings ({}); save it with this handcount", model.display(), key::NET_CONFIG_KEY)
    });
    let json: serde_json::Value = serde_json::from_str(net).unwrap_or_else(|e| panic!("{}: {e}", model.display()));
    // How the views are laid out is the run's (train.json): this image tiles them.
    let report = model.with_file_name("train.json");
    if let Ok(text) = std::fs::read_to_string(&report) {
        println!("cargo:rerun-if-changed={}", report.display());
        let run: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", report.display()));
        let views = run["config"]["views"].as_str();
        assert_eq!(views, Some("tiled"), "{}: the float image runs tiled models", report.display());
    }
    let get = |key: &str| json[key].as_u64().unwrap_or_else(|| panic!("{}: no {key} in handcount.net", model.display()));
    let code = format!(
        "/// The float model's burnpack, in flash, 64-byte aligned: Burn reads\n\
         /// its tensors in place (burnpack aligns them within the file).\n\
         static MODEL: &[u8] = {{\n\
             #[repr(C, align(64))]\n\
             struct Aligned<T: ?Sized>(T);\n\
             static BYTES: &Aligned<[u8]> = &Aligned(*include_bytes!({model:?}));\n\
             &BYTES.0\n\
         }};\n\
         /// The network's settings (`handcount_net::NetConfig` as JSON), from the model file.\n\
         const NET_CONFIG: &str = {net:?};\n\
         /// Side of each view the model reads.\n\
         const VIEW_SIDE: usize = {side};\n",
        model = model.display().to_string(),
        side = get("view_size"),
    );
    std::fs::write(PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("float_model.rs"), code).unwrap();
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if arch == "x86_64" && os == "linux" {
        link::freestanding_linux();
    }
}
