//! Voxelisation [NT03] against the paper's particle counts (Table 1) and on an open mesh.

use std::path::PathBuf;

use icemelt_framework::scene::load_scene;
use icemelt_framework::Simulation;

fn configs() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

fn models() -> PathBuf {
    std::env::var_os("ICEMELT_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/models"))
}

fn count(scene: &str, overrides: &[String]) -> usize {
    let reg = icemelt_stages::registry();
    let loaded =
        load_scene(&configs().join(scene), overrides, &reg).unwrap_or_else(|e| panic!("{e}"));
    let mut s = Simulation::new(loaded, &reg, models()).unwrap();
    s.init().unwrap_or_else(|e| panic!("{e}"));
    s.store.len()
}

#[test]
fn cube_and_sphere_match_the_paper_at_32_cubed() {
    assert_eq!(count("cube.ron", &[]), 13_248);
    let sphere = count("sphere.ron", &[]) as f64;
    assert!(
        (sphere / 7_399.0 - 1.0).abs() < 0.02,
        "sphere {sphere} vs 7,399"
    );
}

#[test]
fn the_open_bunny_voxelises_like_the_closed_one() {
    if !models().join("bunny.obj").is_file() {
        assert!(
            std::env::var_os("ICEMELT_MODELS").is_none(),
            "ICEMELT_MODELS is set but has no bunny.obj"
        );
        let _ = std::io::Write::write_fmt(
            &mut std::io::stderr(),
            format_args!(
                "SKIPPED: no Stanford bunny at {} (set ICEMELT_MODELS)\n",
                models().display()
            ),
        );
        return;
    }
    let closed = count("bunny.ron", &[]) as f64;
    let open = count(
        "bunny.ron",
        &["objects.0.shape.Mesh.path=\"bunny.obj\"".into()],
    ) as f64;
    assert!(
        (open / closed - 1.0).abs() < 0.01,
        "open {open} vs closed {closed}"
    );
    assert!(
        (closed / 22_795.0 - 1.0).abs() < 0.02,
        "closed bunny {closed} vs the paper's 22,795"
    );
}
