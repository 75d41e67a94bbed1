//! Parser robustness: random and mutated scene text and OBJ data give an error or a valid
//! result, never a panic or a hang.

use std::sync::mpsc;
use std::time::Duration;

use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;
use proptest::prelude::*;

const SCENE: &str = include_str!("../../../configs/cube.ron");

const TETRA: &str = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n";

/// Characters the mutations insert: RON and OBJ punctuation, digits, letters, odd bytes.
const ALPHABET: &[char] = &[
    '(', ')', '[', ']', '{', '}', ',', ':', '"', '\'', '/', '*', '.', '-', '+', 'e', 'E', '0', '1',
    '9', ' ', '\n', 'a', 'z', 'N', 'a', 'n', 'i', 'f', 'v', '#', '\\', '\u{0}', 'é', '∞',
];

/// An edit: at a relative position, delete some characters and insert some.
fn edits() -> impl Strategy<Value = Vec<(f64, usize, Vec<usize>)>> {
    proptest::collection::vec(
        (
            0.0..1.0f64,
            0usize..12,
            proptest::collection::vec(0..ALPHABET.len(), 0..6),
        ),
        1..6,
    )
}

fn mutate(text: &str, edits: &[(f64, usize, Vec<usize>)]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for (at, del, ins) in edits {
        let i = ((*at * chars.len() as f64) as usize).min(chars.len());
        let j = (i + del).min(chars.len());
        chars.splice(i..j, ins.iter().map(|&k| ALPHABET[k]));
    }
    chars.into_iter().collect()
}

/// Loads and plans a scene text; any outcome but a panic is fine.
fn load(text: &str) {
    let reg = icemelt_stages::registry();
    if let Ok(loaded) = load_text(text, "fuzz.ron", ".".into(), &[], &reg) {
        let _ = Simulation::new(loaded, &reg, "models".into());
    }
}

/// Loads an OBJ text from a file and places it; any outcome but a panic is fine.
fn load_obj(text: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.obj");
    std::fs::write(&p, text).unwrap();
    if let Ok(m) = icemelt_stages::setup::solid::load_obj(&p) {
        let _ = icemelt_stages::setup::solid::place(
            m,
            &icemelt_framework::scene::Fit::Height(0.1),
            icemelt_framework::glam::Vec3::ZERO,
            "m.obj",
        );
    }
}

/// Runs `f` on another thread and fails if it takes longer than `secs` (a hang).
fn within(secs: u64, f: impl FnOnce() + Send + 'static) {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        f();
        let _ = tx.send(());
    });
    match rx.recv_timeout(Duration::from_secs(secs)) {
        Ok(()) => {}
        Err(mpsc::RecvTimeoutError::Timeout) => panic!("the parsers took over {secs} s: a hang"),
        Err(mpsc::RecvTimeoutError::Disconnected) => panic!("a parser panicked (see above)"),
    }
}

#[test]
fn mutated_and_random_scene_text_never_panics_or_hangs() {
    within(300, || {
        let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
            cases: 300,
            ..ProptestConfig::default()
        });
        runner
            .run(&edits(), |e| {
                load(&mutate(SCENE, &e));
                Ok(())
            })
            .unwrap();
        runner
            .run(&proptest::collection::vec(any::<u8>(), 0..400), |bytes| {
                load(&String::from_utf8_lossy(&bytes));
                Ok(())
            })
            .unwrap();
    });
}

#[test]
fn mutated_and_random_obj_data_never_panics_or_hangs() {
    within(300, || {
        let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
            cases: 300,
            ..ProptestConfig::default()
        });
        runner
            .run(&edits(), |e| {
                load_obj(mutate(TETRA, &e).as_bytes());
                Ok(())
            })
            .unwrap();
        runner
            .run(&proptest::collection::vec(any::<u8>(), 0..400), |bytes| {
                load_obj(&bytes);
                Ok(())
            })
            .unwrap();
    });
}
