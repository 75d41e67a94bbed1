//! GPU stages against their CPU twins (wgpu; on a machine without a GPU, Mesa's lavapipe).
//! Without an adapter the tests say so and pass, unless ICEMELT_REQUIRE_GPU is set (CI sets it
//! after installing lavapipe), in which case they fail.

use std::sync::Arc;

use icemelt_framework::glam::Vec3;
use icemelt_framework::gpu::{Backend, Gpu};
use icemelt_framework::residency::Side;
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

fn gpu() -> Option<Arc<Gpu>> {
    match Gpu::open(Backend::Auto) {
        Ok(Some(g)) => Some(Arc::new(g)),
        other => {
            let why = match other {
                Err(e) => e.to_string(),
                _ => "no adapter".into(),
            };
            assert!(
                std::env::var_os("ICEMELT_REQUIRE_GPU").is_none(),
                "ICEMELT_REQUIRE_GPU is set but no GPU adapter opened: {why}"
            );
            let _ = std::io::Write::write_fmt(
                &mut std::io::stderr(),
                format_args!(
                    "SKIPPED: no GPU adapter ({why}); install mesa-vulkan-drivers for lavapipe\n"
                ),
            );
            None
        }
    }
}

/// A 16-cell ice cube at -5 C in warm air, melting.
const SCENE: &str = r#"(
    frames: 20, frame_time: 0.0333333, substeps: 2, thermal_speedup: 3000.0,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0), temperature: 268.15)],
    planes: [(height: 0.0)],
    air: (temperature: 303.15, coefficient: 25.0),
    effects: ["air", "conduction", "melting"],
    stages: [(type: "Voxelize", params: (cell: Cells(16))), (type: "AirHeat"), (type: "Conduction", params: (scheme: Explicit)),
             (type: "PhaseTransition"), (type: "Diagnostics")],
)"#;

/// Two touching bricks, one at -30 C and one at -1 C, conduction only, 100 s of heat flow
/// in 10 internal substeps a step: heat flows from the warm brick to the cold one.
const BRICKS: &str = r#"(
    frames: 10, frame_time: 0.0333333, substeps: 2, thermal_speedup: 300.0,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [
        (shape: Box(size: (0.02, 0.01, 0.02)), center: (0.0, 0.005, 0.0), temperature: 243.15),
        (shape: Box(size: (0.02, 0.01, 0.02)), center: (0.0, 0.015, 0.0), temperature: 272.15),
    ],
    effects: ["conduction"],
    stages: [(type: "Voxelize", params: (cell: Size(0.002))), (type: "Conduction", params: (scheme: Explicit)), (type: "Diagnostics")],
)"#;

fn sim(text: &str, gpu: Option<Arc<Gpu>>) -> Simulation {
    let reg = icemelt_stages::registry();
    let loaded = load_text(text, "gpu.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.set_gpu(gpu);
    s.init().unwrap();
    s
}

fn run(gpu: Option<Arc<Gpu>>) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
    let mut s = sim(SCENE, gpu);
    let (mut absorbed, mut drift) = (vec![], vec![]);
    for _ in 0..20 {
        let r = s.step().unwrap();
        absorbed.push(r.get("energy_absorbed_J").unwrap());
        drift.push(r.get("mass_drift_rel").unwrap());
    }
    s.sync_host().unwrap();
    let t = s.store.read::<f32>("temperature").unwrap().to_vec();
    (t, absorbed, drift)
}

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

#[test]
fn air_heat_and_conduction_on_the_gpu_match_the_cpu_and_conserve_mass() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    let (t_cpu, e_cpu, _) = run(None);
    let (t_gpu, e_gpu, drift) = run(Some(g));
    // f32 on the GPU against f64 on the CPU: temperatures within 1 mK, heat within 1e-4.
    let w = worst(&t_cpu, &t_gpu);
    assert!(w < 1e-3, "{adapter}: temperatures differ by up to {w} K");
    for (a, b) in e_cpu.iter().zip(&e_gpu) {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs(),
            "{adapter}: heat {a} J (CPU) vs {b} J (GPU)"
        );
    }
    assert!(e_gpu.last().unwrap() > &100.0, "the cube should take heat");
    for d in drift {
        assert!(d.abs() < 1e-6, "{adapter}: mass drift {d}");
    }
}

#[test]
fn conduction_on_the_gpu_matches_the_cpu_and_keeps_the_heat() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    let mut cpu = sim(BRICKS, None);
    let mut dev = sim(BRICKS, Some(g));
    let t0: Vec<f32> = cpu.store.read::<f32>("temperature").unwrap().to_vec();
    let (mut balance, mut stored0, mut substeps) = (0.0f64, None, 0.0);
    for _ in 0..10 {
        cpu.step().unwrap();
        let r = dev.step().unwrap();
        // No source: the heat stored (sensible + latent) stays what it was.
        let stored = r.get("energy_stored_J").unwrap();
        let s0 = *stored0.get_or_insert(stored);
        balance = balance.max((stored - s0).abs());
        substeps += r.get("conduction_substeps").unwrap_or(0.0);
    }
    dev.sync_host().unwrap();
    let (tc, tg) = (
        cpu.store.read::<f32>("temperature").unwrap().to_vec(),
        dev.store.read::<f32>("temperature").unwrap().to_vec(),
    );
    let moved = worst(&t0, &tc);
    assert!(
        moved > 1.0,
        "heat should flow between the bricks (moved {moved} K)"
    );
    // f32 substeps with compensated temperatures on the device against f64 on the CPU:
    // measured on lavapipe, the temperatures are identical after 100 internal substeps (the
    // pairs keep ~1e-14); allow 1 mK.
    let w = worst(&tc, &tg);
    eprintln!("{adapter}: conduction CPU vs GPU: {w} K after {substeps} substeps; stored heat moved by {balance} J");
    assert!(
        w < 1e-3,
        "{adapter}: temperatures differ by up to {w} K after {substeps} internal substeps"
    );
    let (lc, lg) = (
        cpu.store.read::<f32>("latent_heat").unwrap().to_vec(),
        dev.store.read::<f32>("latent_heat").unwrap().to_vec(),
    );
    let scale = lc.iter().fold(1e-9f32, |m, &x| m.max(x.abs()));
    assert!(
        worst(&lc, &lg) <= 1e-3 * scale,
        "{adapter}: latent heat differs"
    );
    // |sum m c T| is ~1e3 J here; the balance must close to 1e-6 of the heat moved.
    let heat_moved: f64 = {
        let m = cpu.store.read::<f32>("mass").unwrap();
        m.iter()
            .zip(t0.iter().zip(&tc))
            .map(|(m, (a, b))| (*m as f64) * 2100.0 * (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / 2.0
    };
    assert!(
        balance < 1e-5 * heat_moved,
        "{adapter}: stored heat changed by {balance} J with {heat_moved} J moved"
    );
}

#[test]
fn copies_happen_only_where_a_side_reads_a_column_written_on_the_other() {
    let Some(g) = gpu() else { return };
    let mut s = sim(SCENE, Some(g));
    let device: Vec<&str> = s
        .plan
        .stages
        .iter()
        .zip(s.sides())
        .filter(|(_, side)| **side == Side::Device)
        .map(|(p, _)| p.name.as_str())
        .collect();
    assert_eq!(device, ["AirHeat", "Conduction"]);
    // The plan: AirHeat uploads what it touches; PhaseTransition (host) downloads what the
    // device stages wrote.
    let copies = s.planned_copies();
    let before = |stage: &str, to: Side| {
        copies
            .iter()
            .filter(|c| c.before == stage && c.to == to)
            .flat_map(|c| c.columns.clone())
            .collect::<Vec<_>>()
    };
    let down = before("PhaseTransition", Side::Host);
    for f in ["temperature", "temperature_lo", "latent_heat"] {
        assert!(
            down.iter().any(|c| c == f),
            "no download of {f}: {copies:?}"
        );
    }
    assert!(before("Conduction", Side::Host).is_empty());
    assert!(
        !before("Conduction", Side::Device)
            .iter()
            .any(|c| c == "temperature"),
        "temperature is fresh on the device after AirHeat: {copies:?}"
    );
    // The run: frame 1 uploads the mirrors; a later frame moves less, and every frame
    // reports its bytes.
    let first = s.step().unwrap().get("gpu_upload_bytes").unwrap();
    let mut later = f64::INFINITY;
    for _ in 0..4 {
        let r = s.step().unwrap();
        later = later.min(r.get("gpu_upload_bytes").unwrap());
        assert!(r.get("gpu_download_bytes").unwrap() > 0.0);
    }
    assert!(first > 0.0 && later < first, "uploads {first} then {later}");
    let t = s.transfers().unwrap();
    assert!(t.uploads > 0 && t.downloads > 0 && t.upload_bytes > 0);
}

/// A 12 mm ice cube on a floor and a block of 216 water particles falling onto it, pulled by
/// the ice-water attraction (`ATTRACTION` is replaced by the stage or by nothing).
const SPLASH: &str = r#"(
    frames: 6, frame_time: 0.0333333, substeps: 2,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.05, 0.02)),
    objects: [(shape: Box(size: (0.012, 0.012, 0.012)), center: (0.0, 0.006, 0.0), temperature: 263.15)],
    planes: [(height: 0.0)],
    effects: ["drops"], outputs: ["particles_vtk"], output_every: 1000,
    stages: [(type: "Voxelize", params: (cell: Cells(8))), ATTRACTION (type: "SphFluid"SPH),
             (type: "Diagnostics")],
)"#;

/// The pressure models the SPH tests run: name, SphFluid parameters.
const MODELS: [(&str, &str); 4] = [
    (
        "weakly compressible",
        ", params: (pressure: WeaklyCompressible)",
    ),
    ("divergence-free (tension, adhesion)", ""),
    (
        "divergence-free (XSPH, no tension)",
        ", params: (pressure: DivergenceFree((xsph: 0.2, surface_tension: 0.0)))",
    ),
    (
        "divergence-free (contact friction)",
        ", params: (pressure: DivergenceFree((contact_friction: 20.0)))",
    ),
];

/// Runs [`SPLASH`] with SphFluid parameters `sph`; `nudge` (m) moves the first particle's start
/// along (1, 1, 1). Positions, densities, substeps, external accelerations of the water, and
/// the solver iterations.
fn splash(
    gpu: Option<Arc<Gpu>>,
    frames: usize,
    attraction: bool,
    nudge: f32,
    sph: &str,
) -> (Vec<Vec3>, Vec<f32>, f64, Vec<Vec3>, f64) {
    use icemelt_framework::Value;
    let stage = if attraction {
        r#"(type: "IceWaterAttraction"),"#
    } else {
        ""
    };
    let scene = SPLASH.replace("ATTRACTION", stage).replace("SPH", sph);
    let mut s = sim(&scene, gpu);
    let spacing = 0.0015f32;
    for i in 0..6 {
        for j in 0..6 {
            for k in 0..6 {
                let x = Vec3::new(i as f32 - 2.5, j as f32, k as f32 - 2.5) * spacing
                    + Vec3::new(0.002, 0.02, 0.001)
                    + Vec3::splat(if i + j + k == 0 { nudge } else { 0.0 });
                s.store
                    .push(
                        &[
                            ("phase", Value::U32(1)),
                            ("mass", Value::F32(1000.0 * spacing.powi(3))),
                            ("position", Value::Vec3(x)),
                        ],
                        None,
                    )
                    .unwrap();
            }
        }
    }
    let (mut substeps, mut iterations) = (0.0, 0.0);
    for _ in 0..frames {
        let r = s.step().unwrap();
        substeps += r.get("sph_substeps").unwrap();
        iterations += r.get("sph_solver_iterations").unwrap_or(0.0);
    }
    s.sync_host().unwrap();
    let phase = s.store.read::<u32>("phase").unwrap().to_vec();
    let pick = |col: Vec<Vec3>| -> Vec<Vec3> {
        col.into_iter()
            .zip(&phase)
            .filter(|(_, &p)| p == 1)
            .map(|(x, _)| x)
            .collect()
    };
    let x = pick(s.store.read::<Vec3>("position").unwrap().to_vec());
    let rho: Vec<f32> = s
        .store
        .read::<f32>("density")
        .unwrap()
        .iter()
        .zip(&phase)
        .filter(|(_, &p)| p == 1)
        .map(|(r, _)| *r)
        .collect();
    let ext = pick(
        s.store
            .read::<Vec3>("external_acceleration")
            .unwrap()
            .to_vec(),
    );
    let lat = s.store.lattice().unwrap();
    let in_ice = x
        .iter()
        .filter(|p| lat.occupied(lat.cell_of_point(**p)))
        .count();
    assert_eq!(in_ice, 0, "water particles inside ice voxels");
    (x, rho, substeps, ext, iterations)
}

#[test]
fn sph_on_the_gpu_matches_the_cpu() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    for (model, sph) in MODELS {
        // Two frames: the block falls freely and starts to hit the ice; after that the contact
        // makes the flow chaotic and f32 rounding differences grow.
        let (xc, rc, sc, _, ic) = splash(None, 2, false, 0.0, sph);
        let (xg, rg, sg, _, ig) = splash(Some(g.clone()), 2, false, 0.0, sph);
        // Deterministic: the grid's cells are sorted, the maxima are exact, sums run in order.
        let (xg2, rg2, ..) = splash(Some(g.clone()), 2, false, 0.0, sph);
        assert!(
            xg == xg2 && rg == rg2,
            "{adapter}, {model}: two GPU runs differ"
        );
        assert_eq!(xc.len(), 216);
        let dx = xc
            .iter()
            .zip(&xg)
            .map(|(a, b)| a.distance(*b))
            .fold(0.0f32, f32::max);
        let drho = rc
            .iter()
            .zip(&rg)
            .map(|(a, b)| (a - b).abs() / a)
            .fold(0.0f32, f32::max);
        let fell = xc.iter().map(|x| 0.02 - x.y).fold(0.0f32, f32::max);
        eprintln!(
            "{adapter}, {model}: CPU vs GPU after {sc} / {sg} substeps ({ic} / {ig} solver iterations): positions {dx} m (fell {fell} m), densities {drho}"
        );
        assert!(fell > 0.01, "{model}: the block should fall ({fell} m)");
        assert_eq!(sc, sg, "{adapter}, {model}: substep counts differ");
        assert!(
            dx < 1e-5,
            "{adapter}, {model}: positions differ by up to {dx} m"
        );
        assert!(
            drho < 1e-3,
            "{adapter}, {model}: densities differ by up to {drho} (relative)"
        );
        // The solves stop at the same iteration but where a mean lands within rounding of
        // its tolerance.
        assert!(
            (ic - ig).abs() <= 0.05 * ic,
            "{adapter}, {model}: solver iterations {ic} (CPU) vs {ig} (GPU)"
        );
    }
}

/// A column of 6 x 8 x 6 water particles of 1 cm at rest in a tank (the walls 0.085 spacings
/// off), let settle for 0.6 s with the divergence-free solver.
const COLUMN: &str = r#"(
    frames: 12, frame_time: 0.05, substeps: 1,
    domain: (min: (0.0, 0.0, 0.0), max: (0.0617, 0.2, 0.0617)),
    objects: [], effects: ["drops"],
    stages: [
        (type: "Voxelize", params: (cell: Size(0.02))),
        (type: "WaterBlock", params: (min: (0.00085, 0.00085, 0.00085),
            max: (0.06085, 0.08085, 0.06085), spacing: 0.01, temperature: 293.15)),
        (type: "SphFluid"),
        (type: "WaterProbe", params: (column: true)),
        (type: "Diagnostics"),
    ],
)"#;

/// Runs [`COLUMN`]: the last frame's densities of the water, and per frame the share of the
/// weight the solid's pressure carries and the guard's.
fn column(gpu: Option<Arc<Gpu>>) -> (Vec<f32>, Vec<[f64; 2]>) {
    let mut s = sim(COLUMN, gpu);
    let mut frames = vec![];
    for _ in 0..12 {
        let r = s.step().unwrap();
        frames.push([
            r.get("sph_pressure_support").unwrap(),
            r.get("sph_guard_support").unwrap(),
        ]);
    }
    s.sync_host().unwrap();
    let phase = s.store.read::<u32>("phase").unwrap().to_vec();
    let rho = s.store.read::<f32>("density").unwrap();
    let rho = rho
        .iter()
        .zip(&phase)
        .filter(|(_, &p)| p == 1)
        .map(|(r, _)| *r)
        .collect();
    (rho, frames)
}

#[test]
fn a_resting_column_on_the_gpu_stands_on_its_pressure_as_on_the_cpu() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    let (rc, fc) = column(None);
    let (rg, fg) = column(Some(g));
    assert_eq!(rc.len(), 288);
    assert_eq!(rg.len(), 288, "{adapter}: water particles made or lost");
    let median = |r: &[f32]| {
        let mut r = r.to_vec();
        r.sort_by(f32::total_cmp);
        r[r.len() / 2]
    };
    let (mc, mg) = (median(&rc), median(&rg));
    let last = |f: &[[f64; 2]], k: usize| f[f.len() - 4..].iter().map(|a| a[k]).sum::<f64>() / 4.0;
    eprintln!(
        "{adapter}: resting column, median density {mc} (CPU) / {mg} (GPU); pressure support {:.5} / {:.5}; guard {:.2e} / {:.2e}",
        last(&fc, 0),
        last(&fg, 0),
        last(&fc, 1),
        last(&fg, 1),
    );
    assert!(
        (mg / 1000.0 - 1.0).abs() < 2e-3 && (mg - mc).abs() < 0.2,
        "{adapter}: median density {mg} on the GPU, {mc} on the CPU"
    );
    // Hydrostatic on both: the floor's pressure carries the weight (the pressure on the floor
    // is rho_0 g H), the guard next to nothing. (Each particle's pressure is a Lagrange
    // multiplier that scatters by 50-150 Pa: too noisy to compare particle by particle.)
    for (side, f) in [("CPU", &fc), ("GPU", &fg)] {
        assert!(
            (last(f, 0) - 1.0).abs() < 5e-3,
            "{adapter}: {side} pressure support {}",
            last(f, 0)
        );
        assert!(
            last(f, 1) < 1e-3,
            "{adapter}: {side} guard support {}",
            last(f, 1)
        );
    }
}

#[test]
fn attraction_on_the_gpu_matches_the_cpu_and_the_coupled_flow_stays_sane() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    // One frame: the pull of the first substeps is the same to f32 rounding.
    let (_, _, _, ec, _) = splash(None, 1, true, 0.0, "");
    let (_, _, _, eg, _) = splash(Some(g.clone()), 1, true, 0.0, "");
    let scale = ec.iter().map(|a| a.length()).fold(0.0f32, f32::max);
    let dext = ec
        .iter()
        .zip(&eg)
        .map(|(a, b)| a.distance(*b))
        .fold(0.0f32, f32::max)
        / scale;
    assert!(
        scale > 1.0,
        "the attraction should act (largest {scale} m/s^2)"
    );
    assert!(
        dext < 1e-3,
        "{adapter}: attraction differs by {dext} of the largest"
    );
    // Longer, the 1/d pull makes the splash chaotic: on the CPU alone, moving one particle's
    // start by 0.1 um moves the block's centre of mass by 0.9-2.3 mm after 4 frames (one
    // nudge says little: the largest of three is the spread). So the coupled GPU run is held
    // to the invariants (finite, inside the domain, out of the ice voxels: checked in
    // `splash`) and its centre of mass to within 3x that spread of the CPU's.
    let (xc, ..) = splash(None, 4, true, 0.0, "");
    let nudged: Vec<Vec<Vec3>> = [1e-7, -1e-7, 3e-7]
        .into_iter()
        .map(|dx| splash(None, 4, true, dx, "").0)
        .collect();
    let (xg, ..) = splash(Some(g), 4, true, 0.0, "");
    let centre = |x: &[Vec3]| x.iter().copied().sum::<Vec3>() / x.len() as f32;
    for p in &xg {
        assert!(p.is_finite(), "{adapter}: non-finite position");
        assert!(
            p.y >= 0.0 && p.y <= 0.05 && p.x.abs() <= 0.02 && p.z.abs() <= 0.02,
            "{p}"
        );
    }
    let d = centre(&xc).distance(centre(&xg));
    let spread = nudged
        .iter()
        .map(|xn| centre(&xc).distance(centre(xn)))
        .fold(0.0f32, f32::max);
    eprintln!("{adapter}: coupled flow, centres of mass {d} m apart after 4 frames (CPU spread {spread} m)");
    assert!(
        spread > 0.0 && d < 3.0 * spread.max(1e-4),
        "{adapter}: centres of mass {d} m apart, CPU spread {spread} m"
    );
}

#[test]
fn density_field_on_the_gpu_matches_the_cpu() {
    use icemelt_stages::surface::sparse_grid::SparseGrid;
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    let text = SCENE
        .replace(
            r#"effects: ["air", "conduction", "melting"],"#,
            r#"effects: ["air", "conduction", "melting", "surface"], outputs: ["surface_stats"], output_every: 1,"#,
        )
        .replace(
            r#"(type: "Diagnostics")"#,
            r#"(type: "DensityField"), (type: "MarchingCubes"), (type: "Diagnostics")"#,
        );
    let field = |gpu| {
        let mut s = sim(&text, gpu);
        for _ in 0..8 {
            s.step().unwrap();
        }
        let f = s
            .resources
            .get::<SparseGrid>("density_field")
            .unwrap()
            .clone();
        f
    };
    let (a, b) = (field(None), field(Some(g)));
    assert_eq!(a.cubes, b.cubes, "{adapter}: different bands");
    assert!(a.sample_count() > 1000);
    assert_eq!(
        a.sample_count(),
        b.sample_count(),
        "{adapter}: different corners"
    );
    let worst = a
        .samples()
        .map(|(k, v)| (v - b.get(k).unwrap_or(f32::INFINITY)).abs())
        .fold(0.0f32, f32::max);
    eprintln!(
        "{adapter}: density field CPU vs GPU at {} corners: {worst}",
        a.sample_count()
    );
    assert!(
        worst < 1e-4,
        "{adapter}: field values differ by up to {worst}"
    );
}

/// A 16-cell cube under a radiant panel and beside a point heater, radiation only.
const RADIANT: &str = r#"(
    frames: 6, frame_time: 0.0333333, substeps: 2, thermal_speedup: 300.0, seed: 7,
    domain: (min: (-0.04, 0.0, -0.04), max: (0.04, 0.08, 0.04)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0), temperature: 263.15)],
    planes: [(height: 0.0)],
    sources: [
        (shape: Panel(center: (0.0, 0.05, 0.0), normal: (0.0, -1.0, 0.0), size: (0.04, 0.04)),
         temperature: 600.0, emissivity: 0.9),
        (shape: Point(position: (0.03, 0.01, 0.0), power: 20.0)),
    ],
    effects: ["radiation"],
    stages: [(type: "Voxelize", params: (cell: Cells(16))), (type: "PanelRadiation"),
             (type: "PointRadiation"), (type: "Diagnostics")],
)"#;

#[test]
fn photon_tracing_on_the_gpu_keeps_the_budget_and_matches_the_cpu_statistically() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    let run = |gpu: Option<Arc<Gpu>>| {
        let mut s = sim(RADIANT, gpu);
        let mut rows = vec![];
        for _ in 0..6 {
            let r = s.step().unwrap();
            rows.push((
                r.get("energy_absorbed_J").unwrap(),
                r.get("energy_stored_J").unwrap(),
            ));
        }
        s.sync_host().unwrap();
        let led = (
            s.ledger.get("radiation_emitted_J"),
            s.ledger.get("radiation_escaped_J"),
        );
        let t = s.store.read::<f32>("temperature").unwrap().to_vec();
        (rows, led, t)
    };
    let (cpu, led_c, _) = run(None);
    let (dev, led_g, t1) = run(Some(g.clone()));
    let (_, _, t2) = run(Some(g));
    // The budget: absorbed + escaped = emitted, and the same emission as the CPU.
    let (absorbed, stored) = *dev.last().unwrap();
    assert!(
        ((absorbed + led_g.1) - led_g.0).abs() <= 1e-9 * led_g.0,
        "{adapter}: budget"
    );
    assert!((led_c.0 - led_g.0).abs() <= 1e-12 * led_c.0);
    // The heat landed is the CPU's to within photon noise (20,000 photons a step: ~0.4%).
    let a_cpu = cpu.last().unwrap().0;
    eprintln!("{adapter}: photons: absorbed {absorbed} J (GPU) vs {a_cpu} J (CPU) of {} J emitted; stored {stored} J", led_g.0);
    assert!(
        (absorbed - a_cpu).abs() <= 0.03 * a_cpu,
        "{adapter}: absorbed {absorbed} J vs {a_cpu} J on the CPU"
    );
    // The heat stored is the heat booked, and the device path is deterministic.
    assert!(
        (stored - absorbed).abs() <= 1e-5 * absorbed,
        "{adapter}: stored {stored} J, absorbed {absorbed} J"
    );
    assert_eq!(t1, t2, "{adapter}: two GPU runs differ");
}

/// The compensated sums of `support/shaders/common.wgsl` keep their low bits on the device: an
/// optimiser that treats f32 sums as exact (lavapipe's does) folds a plain two-sum's error
/// term to 0, and a thousand 0.1 uK steps on 273.15 K would vanish.
#[test]
fn compensated_sums_on_the_device_keep_their_low_bits() {
    use icemelt_framework::bytemuck;
    use icemelt_framework::wgpu::BufferUsages;
    let Some(g) = gpu() else { return };
    let src = format!(
        "{}{}{}",
        include_str!("../../src/support/shaders/common.wgsl"),
        include_str!("../../src/support/shaders/lattice.wgsl"),
        r#"
@group(0) @binding(0) var<storage, read_write> out: array<f32>;
@group(0) @binding(1) var<storage, read> lattice: array<u32>;
@compute @workgroup_size(1)
fn main() {
    var p = vec2<f32>(out[0], 0.0);
    for (var i = 0; i < 1000; i++) {
        p = pair_add(p, out[1]);
    }
    out[2] = p.x;
    out[3] = p.y;
}
"#
    );
    let t0 = 273.15f32 - 4.0 * 3.0517578e-5;
    let data = [t0, 1e-7, 0.0, 0.0];
    let buf = g.buffer_with("pair", bytemuck::cast_slice(&data), BufferUsages::STORAGE);
    let zero = g.buffer_with("opaque", &[0u8; 16], BufferUsages::UNIFORM);
    let p = g.pipeline("pair test", &src, "main").unwrap();
    let b = g
        .bind(
            "pair test",
            &p,
            &[(0, buf.as_entire_binding()), (63, zero.as_entire_binding())],
        )
        .unwrap();
    g.dispatch("pair test", &[(&p, &b, 1)]).unwrap();
    let out = g.read_back(&[(&buf, 16)]).unwrap();
    let v: &[f32] = bytemuck::cast_slice(&out[0]);
    let got = v[2] as f64 + v[3] as f64;
    let want = t0 as f64 + 1000.0 * 1e-7f32 as f64;
    assert!(
        (got - want).abs() < 1e-8,
        "{}: {got} K, expected {want} K (low bits lost)",
        g.adapter
    );
}
