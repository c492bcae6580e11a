/// The burnpack metadata key under which a saved model carries its
/// `NetConfig` as JSON (`model_file::save`
/// writes it, `saved_config` and the float image's build script read it;
/// the build script includes this file, so the key is written once).
pub const NET_CONFIG_KEY: &str = "handcount.net";
