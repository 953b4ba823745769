//! The Robust-WAM stage and the trainer talk to the WAM abstraction only: no file under
//! src/robust or src/train names a family (issue 14's "done when").

use std::path::Path;

#[test]
fn robust_and_train_name_no_family() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let names = [
        "fastwam", "geact", "ge-act", "ge_act", "lingbot", "wan2", "ltx",
    ];
    let mut hits = vec![];
    for dir in ["src/robust", "src/train"] {
        let mut files: Vec<_> = std::fs::read_dir(root.join(dir))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "rs"))
            .collect();
        files.sort();
        assert!(!files.is_empty(), "{dir}");
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap().to_lowercase();
            for (i, line) in text.lines().enumerate() {
                for n in names {
                    if line.contains(n) {
                        hits.push(format!(
                            "{}:{}: `{n}` in {}",
                            f.display(),
                            i + 1,
                            line.trim()
                        ));
                    }
                }
            }
        }
    }
    assert!(
        hits.is_empty(),
        "family names in src/robust or src/train:\n{}",
        hits.join("\n")
    );
}
