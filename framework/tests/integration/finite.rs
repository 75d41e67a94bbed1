//! The scheduler stops a run whose store holds a NaN or an infinity, before the frame's outputs,
//! and names the field, the particle and the stage that writes it.

use std::path::PathBuf;

use icemelt_framework::registry::{Origin, Registry};
use icemelt_framework::scene::load_text;
use icemelt_framework::{
    Field, ParamDoc, SetupCtx, Simulation, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

const HEAT: Field<f32> = Field::f32("heat", "J", "test heat", 0.0);

/// Divides by `(poison_at - frame)`: infinite at frame `poison_at`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Divider {
    poison_at: u32,
}

impl StageType for Divider {
    const NAME: &'static str = "Divider";
    const SUMMARY: &'static str = "test stage that eventually divides by zero";
    const PARAMS: &'static [ParamDoc] = &[];
}

#[typetag::serde]
impl Stage for Divider {
    fn info(&self) -> StageInfo {
        StageInfo::new("test").updates(&[&HEAT])
    }
    fn init(&mut self, setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        for _ in 0..3 {
            setup
                .store
                .push(&[], None)
                .map_err(|e| StageError::Other(e.to_string()))?;
        }
        Ok(())
    }
    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let frame = ctx.time().frame;
        let mut h = ctx.write(&HEAT)?;
        h[1] = 1.0 / (self.poison_at as f32 - frame as f32);
        Ok(())
    }
}

/// The report every plan needs.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Quiet {}

impl StageType for Quiet {
    const NAME: &'static str = "Quiet";
    const SUMMARY: &'static str = "test report that reports nothing";
    const PARAMS: &'static [ParamDoc] = &[];
}

#[typetag::serde]
impl Stage for Quiet {
    fn info(&self) -> StageInfo {
        StageInfo::new("output").output("report").reads(&[&HEAT])
    }
    fn run(&mut self, _: &mut StageCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }
}

fn sim(poison_at: u32) -> Simulation {
    let mut r = Registry::new();
    r.register::<Divider>(Origin::Builtin).unwrap();
    r.register::<Quiet>(Origin::Builtin).unwrap();
    let text = format!(
        r#"(name: "finite", frames: 5, frame_time: 0.1, substeps: 1,
            domain: (min: (0.0, 0.0, 0.0), max: (1.0, 1.0, 1.0)),
            effects: [], outputs: [],
            stages: [(type: "Divider", params: (poison_at: {poison_at})), (type: "Quiet")])"#
    );
    let loaded = load_text(&text, "finite.ron", PathBuf::from("."), &[], &r).unwrap();
    let mut s = Simulation::new(loaded, &r, PathBuf::from(".")).unwrap();
    s.init().unwrap();
    s
}

#[test]
fn an_infinite_value_stops_the_run_and_names_field_particle_and_stage() {
    let mut s = sim(3);
    s.step().unwrap();
    s.step().unwrap();
    let e = s.step().unwrap_err().to_string();
    for want in [
        "Divider",
        "frame 3",
        "field 'heat'",
        "particle 1",
        "inf",
        "frame_time",
    ] {
        assert!(e.contains(want), "'{want}' missing in: {e}");
    }
}

#[test]
fn finite_values_run_to_the_end() {
    let mut s = sim(100);
    for _ in 0..5 {
        s.step().unwrap();
    }
}
