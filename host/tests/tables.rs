//! The shipped models' tables in README.md and models/README.md are what
//! `handcount::tables` writes from the committed measurements (rewrite them
//! with `cargo run -p handcount --example tables`).
use std::path::Path;

#[test]
fn the_shipped_model_tables_match_the_committed_measurements() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let table = handcount::tables::shipped_models(&root.join("models")).unwrap();
    for file in handcount::tables::FILES {
        let text = std::fs::read_to_string(root.join(file)).unwrap();
        let want = handcount::tables::with_table(&text, &table)
            .unwrap_or_else(|| panic!("{file}: no table markers ({})", handcount::tables::BEGIN));
        assert!(
            want == text,
            "{file}: the shipped-models table differs from the measurements; run `cargo run -p handcount --example tables`"
        );
    }
}
