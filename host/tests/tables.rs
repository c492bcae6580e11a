//! The shipped models' tables in README.md, models/README.md and the model
//! cards are what `handcount::tables` writes from the committed
//! measurements (rewrite them with `cargo run -p handcount --example tables`).
use std::path::Path;

#[test]
fn the_shipped_model_tables_match_the_committed_measurements() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let files = handcount::tables::written(&root).unwrap();
    assert_eq!(files.len(), handcount::tables::FILES.len() + handcount::tables::SHAPES.len());
    // Every shipped card carries all its tables (written() skips a table
    // whose section a card does not have yet).
    for shape in handcount::tables::SHAPES {
        let card = std::fs::read_to_string(root.join("models").join(shape).join("README.md")).unwrap();
        for name in handcount::tables::CARD_TABLES {
            assert!(card.contains(&handcount::tables::card_begin(name)), "{shape}: no {name} table");
        }
    }
    for (path, text, want) in files {
        assert!(
            want == text,
            "{}: a table differs from the measurements; run `cargo run -p handcount --example tables`",
            path.display()
        );
    }
}
