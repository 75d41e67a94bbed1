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

/// `path` (`a`, `a.b`, `a.Variant.b`, `a.Variant`) with the value `v`, as RON struct fields.
fn nested(path: &[&str], v: &str) -> String {
    let upper = |s: &str| s.starts_with(char::is_uppercase);
    match path {
        [k] => format!("{k}: {v}"),
        [k, var] if upper(var) => format!("{k}: {var}({v})"),
        [k, var, rest @ ..] if upper(var) => format!("{k}: {var}(({}))", nested(rest, v)),
        [k, rest @ ..] => format!("{k}: ({})", nested(rest, v)),
        [] => unreachable!(),
    }
}

/// A parameter's documented range is what its stage's `validate` enforces: for every built-in
/// stage, a value outside each ranged parameter's range is refused with an error naming the
/// parameter's path (a range that only the docs hold would let a bad scene run).
#[test]
fn every_ranged_parameter_of_every_built_in_stage_refuses_a_value_outside_its_range() {
    use icemelt::framework::registry::Origin;
    use icemelt::framework::Accepts;
    let registry = icemelt::registry();
    let base = std::fs::read_to_string(root().join("configs/default.ron")).unwrap();
    let head = &base[..base.find("stages: [").unwrap()];
    let mut checked = 0;
    for e in registry.entries().filter(|e| e.origin == Origin::Builtin) {
        for p in e.params {
            // Integral values stay integers (RON reads an integer into a float field too).
            let bad = match p.accepts {
                Accepts::Any => continue,
                Accepts::Range(_, hi) if hi.is_finite() => 2.0 * hi + 1.0,
                Accepts::Range(lo, _) | Accepts::Above(lo) => lo,
            };
            let v = if bad.fract() == 0.0 && bad.abs() < 1e15 {
                format!("{}", bad as i64)
            } else {
                format!("{bad:e}")
            };
            let path: Vec<&str> = p.name.split('.').collect();
            let stage = format!("(type: \"{}\", params: ({}))", e.name, nested(&path, &v));
            let first = if e.name == "Voxelize" {
                String::new()
            } else {
                "(type: \"Voxelize\"), ".into()
            };
            let text = format!("{head}stages: [{first}{stage}],\n)");
            let got =
                icemelt::framework::scene::load_text(&text, "range.ron", root(), &[], &registry);
            match got {
                Ok(_) => panic!("{}.{} = {v} was accepted ({:?})", e.name, p.name, p.accepts),
                Err(err) => {
                    let msg = err.to_string();
                    assert!(
                        msg.contains(&format!("({}).{}", e.name, p.name)),
                        "{}.{} = {v}: the error does not name it: {msg}",
                        e.name,
                        p.name
                    );
                }
            }
            checked += 1;
        }
    }
    eprintln!("{checked} ranged parameters refused a value outside their range");
    assert!(checked >= 40, "only {checked} ranged parameters");
}
