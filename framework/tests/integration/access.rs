//! The context refuses any access a stage did not declare in its `info()`: reading a field of
//! the store it does not read, writing a field it only reads, the whole store or the lattice without the
//! key for them. The refusal stops the run and names the access and the stage.

use std::path::PathBuf;

use icemelt_framework::registry::{Origin, Registry};
use icemelt_framework::scene::load_text;
use icemelt_framework::{
    Field, ParamDoc, SetupCtx, Simulation, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

const HEAT: Field<f32> = Field::f32("heat", "J", "test heat", 0.0);
const COLD: Field<f32> = Field::f32("cold", "J", "test cold", 0.0);
/// A field of the store that only the report declares.
const ELSEWHERE: Field<f32> = Field::f32("elsewhere", "J", "test field of another stage", 0.0);

/// Reads `heat`, writes `cold`; in its run it tries the access named by `attempt`.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Sneaky {
    attempt: String,
}

impl StageType for Sneaky {
    const NAME: &'static str = "Sneaky";
    const SUMMARY: &'static str = "test stage that tries an access it may not have declared";
    const PARAMS: &'static [ParamDoc] = &[];
}

#[typetag::serde]
impl Stage for Sneaky {
    fn info(&self) -> StageInfo {
        StageInfo::new("test").reads(&[&HEAT]).writes(&[&COLD])
    }
    fn init(&mut self, setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        setup
            .store
            .push(&[], None)
            .map_err(|e| StageError::Other(e.to_string()))?;
        Ok(())
    }
    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        match self.attempt.as_str() {
            "declared" => {
                let h = ctx.read(&HEAT)?[0];
                ctx.write(&COLD)?[0] = -h;
            }
            "read_undeclared" => {
                ctx.read(&ELSEWHERE)?;
            }
            "write_read_only" => {
                ctx.write(&HEAT)?;
            }
            "whole_store" => {
                ctx.store()?;
            }
            "lattice" => {
                ctx.lattice()?;
            }
            "named" => {
                // By name: allowed as declared, and the element type is checked at run time.
                let h = ctx.read_named::<f32>(HEAT.name)?[0];
                ctx.write_named::<f32>(COLD.name)?[0] = -h;
                if ctx.read_named::<u32>(HEAT.name).is_ok() {
                    return Err(StageError::Other("heat read as u32".into()));
                }
                ctx.read_named::<f32>(ELSEWHERE.name)?;
            }
            other => return Err(StageError::Other(format!("unknown attempt {other}"))),
        }
        Ok(())
    }
}

/// The report every plan needs; it reads what `Sneaky` writes, so both stay in the plan.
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
        StageInfo::new("output")
            .output("report")
            .reads(&[&COLD, &ELSEWHERE])
    }
    fn run(&mut self, _: &mut StageCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }
}

fn step(attempt: &str) -> Result<(), String> {
    let mut r = Registry::new();
    r.register::<Sneaky>(Origin::Builtin).unwrap();
    r.register::<Quiet>(Origin::Builtin).unwrap();
    let text = format!(
        r#"(name: "access", frames: 1, frame_time: 0.1, substeps: 1,
            domain: (min: (0.0, 0.0, 0.0), max: (1.0, 1.0, 1.0)),
            effects: [], outputs: [],
            stages: [(type: "Sneaky", params: (attempt: "{attempt}")), (type: "Quiet")])"#
    );
    let loaded = load_text(&text, "access.ron", PathBuf::from("."), &[], &r).unwrap();
    let mut s = Simulation::new(loaded, &r, PathBuf::from(".")).unwrap();
    s.init().unwrap();
    s.step().map(|_| ()).map_err(|e| e.to_string())
}

#[test]
fn declared_reads_and_writes_are_allowed() {
    step("declared").unwrap();
}

#[test]
fn an_undeclared_read_or_write_is_refused_naming_the_access_and_the_stage() {
    for (attempt, access) in [
        ("read_undeclared", "a read of field 'elsewhere'"),
        ("write_read_only", "a write of field 'heat'"),
        ("whole_store", "a read of all fields (the whole store)"),
        ("lattice", "a read of the particle set (the lattice)"),
        ("named", "a read of field 'elsewhere'"),
    ] {
        let e = step(attempt).expect_err(attempt);
        assert_eq!(
            e,
            format!("stage 'Sneaky' failed: {access} that its info() does not declare"),
            "{attempt}"
        );
    }
}
