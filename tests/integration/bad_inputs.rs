//! The bad-input corpus in `tests/bad_inputs/`: every scene there (and the meshes they name)
//! is wrong in one way, listed with the text its error must contain in `expected.txt`. Each
//! must exit with code 2, name its file with the line and column or the field, not panic, and
//! leave no run directory behind.

use crate::common::*;

#[test]
fn every_bad_input_exits_2_names_the_file_and_leaves_nothing() {
    let dir = root().join("tests/bad_inputs");
    let expected: Vec<(String, String)> = std::fs::read_to_string(dir.join("expected.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let (f, e) = l.split_once(": ").expect("`file: expected text`");
            (f.to_string(), e.to_string())
        })
        .collect();
    let mut scenes: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".ron"))
        .collect();
    scenes.sort();
    let listed: Vec<&str> = expected.iter().map(|(f, _)| f.as_str()).collect();
    for s in &scenes {
        assert!(
            listed.contains(&s.as_str()),
            "{s} has no line in expected.txt"
        );
    }
    assert_eq!(
        scenes.len(),
        expected.len(),
        "expected.txt names missing files"
    );
    assert!(scenes.len() >= 30, "the corpus has {} files", scenes.len());
    let tmp = tempfile::tempdir().unwrap();
    for (i, (file, want)) in expected.iter().enumerate() {
        let out = tmp.path().join(format!("run{i}"));
        let o = run(&[
            "run",
            dir.join(file).to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "-q",
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{file}: {err}");
        assert!(!err.contains("panicked"), "{file} panicked: {err}");
        assert!(
            err.contains(&format!("{file}:")),
            "{file} is not named: {err}"
        );
        assert!(
            err.contains(want.as_str()),
            "{file}: expected '{want}' in: {err}"
        );
        assert!(
            is_empty_dir(&out),
            "{file} left output in {}",
            out.display()
        );
    }
}
