//! Ordering, pruning and cycle detection on small synthetic graphs.

use icemelt_framework::graph::plan;
use icemelt_framework::registry::{Origin, Registry};
use icemelt_framework::{
    GraphError, Key, ParamDoc, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

fn leak(s: &str) -> &'static str {
    Box::leak(s.to_string().into_boxed_str())
}

/// Synthetic stages: access lists given as "f:name" (field) or "r:name" (resource).
macro_rules! probe {
    ($t:ident) => {
        #[derive(Clone, Debug, Default, Serialize, Deserialize)]
        struct $t {
            reads: Vec<String>,
            writes: Vec<String>,
            effect: Option<String>,
            output: Option<String>,
        }
        impl StageType for $t {
            const NAME: &'static str = stringify!($t);
            const SUMMARY: &'static str = "synthetic";
            const PARAMS: &'static [ParamDoc] = &[];
        }
        #[typetag::serde]
        impl Stage for $t {
            fn info(&self) -> StageInfo {
                let key = |s: &String| match s.split_once(':') {
                    Some(("r", n)) => Key::resource(n),
                    Some(("f", n)) => Key::field(n),
                    _ => Key::Particles,
                };
                let mut i = StageInfo::new("test");
                i.reads = self.reads.iter().map(key).collect();
                i.writes = self.writes.iter().map(key).collect();
                i.effect = self.effect.as_deref().map(leak);
                i.output = self.output.as_deref().map(leak);
                i
            }
            fn run(&mut self, _: &mut StageCtx<'_>) -> Result<(), StageError> {
                Ok(())
            }
        }
    };
}
probe!(A);
probe!(B);
probe!(C);
probe!(D);
probe!(Report);

fn v(x: &[&str]) -> Vec<String> {
    x.iter().map(|s| s.to_string()).collect()
}

fn registry() -> Registry {
    let mut r = Registry::new();
    r.register::<A>(Origin::Builtin).unwrap();
    r.register::<B>(Origin::Builtin).unwrap();
    r.register::<C>(Origin::Builtin).unwrap();
    r.register::<D>(Origin::Builtin).unwrap();
    r.register::<Report>(Origin::Builtin).unwrap();
    r
}

/// Effects and outputs must be known to the registry: register defaults that declare them.
fn registry_with(effects: &[&str], outputs: &[&str]) -> Registry {
    let mut r = registry();
    // Known names come from the registered defaults, so add probes that declare them.
    for (i, e) in effects.iter().enumerate() {
        let mut e2 = r.get("A").unwrap().clone();
        e2.name = leak(&format!("effect_{i}"));
        e2.info.effect = Some(leak(e));
        r.insert(e2).unwrap();
    }
    for (i, o) in outputs.iter().enumerate() {
        let mut e2 = r.get("Report").unwrap().clone();
        e2.name = leak(&format!("output_{i}"));
        e2.info.output = Some(leak(o));
        r.insert(e2).unwrap();
    }
    r
}

fn report(reads: &[&str]) -> Box<dyn Stage> {
    Box::new(Report {
        reads: v(reads),
        output: Some("report".into()),
        ..Default::default()
    })
}

fn names(p: &icemelt_framework::graph::Plan) -> Vec<String> {
    p.stages.iter().map(|s| s.name.clone()).collect()
}

#[test]
fn resources_order_producer_before_consumer_and_fields_keep_scene_order() {
    let r = registry_with(&[], &["report"]);
    // C consumes a resource that D (listed later) produces: D must move before C.
    let stages: Vec<Box<dyn Stage>> = vec![
        Box::new(A {
            writes: v(&["f:t"]),
            ..Default::default()
        }),
        Box::new(C {
            reads: v(&["r:mesh"]),
            writes: v(&["f:img"]),
            ..Default::default()
        }),
        Box::new(D {
            reads: v(&["f:t"]),
            writes: v(&["r:mesh"]),
            ..Default::default()
        }),
        // Field hazard against scene order: B reads t, listed after A: stays after A.
        Box::new(B {
            reads: v(&["f:t"]),
            writes: v(&["f:u"]),
            ..Default::default()
        }),
        report(&["f:img", "f:u"]),
    ];
    let p = plan(stages, &[], &[], &r).unwrap();
    assert_eq!(names(&p), ["A", "D", "C", "B", "Report"]);
    assert!(p.dropped.is_empty());
}

#[test]
fn independent_stages_keep_scene_order() {
    let r = registry_with(&[], &["report"]);
    let stages: Vec<Box<dyn Stage>> = vec![
        Box::new(B {
            writes: v(&["f:b"]),
            ..Default::default()
        }),
        Box::new(A {
            writes: v(&["f:a"]),
            ..Default::default()
        }),
        report(&["f:a", "f:b"]),
    ];
    let p = plan(stages, &[], &[], &r).unwrap();
    assert_eq!(names(&p), ["B", "A", "Report"]);
}

#[test]
fn a_resource_cycle_is_an_error_that_names_it() {
    let r = registry_with(&[], &["report"]);
    let stages: Vec<Box<dyn Stage>> = vec![
        Box::new(A {
            reads: v(&["r:x"]),
            writes: v(&["r:y"]),
            ..Default::default()
        }),
        Box::new(B {
            reads: v(&["r:y"]),
            writes: v(&["r:x"]),
            ..Default::default()
        }),
        report(&["r:x", "r:y"]),
    ];
    let err = plan(stages, &[], &[], &r).err().expect("cycle");
    assert_eq!(
        err,
        GraphError::Cycle(vec!["A".into(), "B".into(), "A".into()])
    );
    assert_eq!(err.to_string(), "stage ordering has a cycle: A -> B -> A");
}

#[test]
fn a_field_feedback_loop_is_not_a_cycle() {
    // State carried from step to step: heat reads mass, melting writes mass; fine in scene order.
    let r = registry_with(&[], &["report"]);
    let stages: Vec<Box<dyn Stage>> = vec![
        Box::new(A {
            reads: v(&["f:mass"]),
            writes: v(&["f:heat"]),
            ..Default::default()
        }),
        Box::new(B {
            reads: v(&["f:heat"]),
            writes: v(&["f:mass"]),
            ..Default::default()
        }),
        report(&["f:mass"]),
    ];
    let p = plan(stages, &[], &[], &r).unwrap();
    assert_eq!(names(&p), ["A", "B", "Report"]);
}

#[test]
fn no_images_requested_builds_no_renderer_and_nothing_that_only_feeds_it() {
    let r = registry_with(&["drops"], &["report", "images"]);
    let stages: Vec<Box<dyn Stage>> = vec![
        Box::new(A {
            writes: v(&["f:t"]),
            ..Default::default()
        }),
        // A BVH builder that only feeds the renderer.
        Box::new(B {
            reads: v(&["f:t"]),
            writes: v(&["r:bvh"]),
            ..Default::default()
        }),
        Box::new(C {
            reads: v(&["r:bvh"]),
            output: Some("images".into()),
            ..Default::default()
        }),
        report(&["f:t"]),
    ];
    let p = plan(stages, &[], &[], &r).unwrap();
    assert_eq!(names(&p), ["A", "Report"]);
    assert_eq!(p.dropped.len(), 2);
    assert_eq!(p.dropped[0].name, "B");
    assert!(
        p.dropped[0].reason.contains("read by no live stage"),
        "{}",
        p.dropped[0].reason
    );
    assert_eq!(p.dropped[1].reason, "output 'images' is not requested");
}

#[test]
fn without_the_drops_effect_no_fluid_stage_runs() {
    let r = registry_with(&["drops", "melting"], &["report"]);
    let fluid = |e: &str| D {
        reads: v(&["f:x"]),
        writes: v(&["f:x"]),
        effect: Some(e.into()),
        ..Default::default()
    };
    let stages: Vec<Box<dyn Stage>> = vec![Box::new(fluid("drops")), report(&["f:x"])];
    let p = plan(stages, &["melting".into()], &[], &r).unwrap();
    assert_eq!(names(&p), ["Report"]);
    assert_eq!(p.dropped[0].reason, "effect 'drops' is off");
    let stages: Vec<Box<dyn Stage>> = vec![Box::new(fluid("drops")), report(&["f:x"])];
    let p = plan(stages, &["drops".into()], &[], &r).unwrap();
    assert_eq!(names(&p), ["D", "Report"]);
}

#[test]
fn unknown_effects_and_outputs_and_missing_producers_are_errors() {
    let r = registry_with(&["air"], &["report", "images"]);
    let e = plan(vec![], &["aer".into()], &[], &r).err().unwrap();
    assert!(matches!(e, GraphError::UnknownEffect { .. }), "{e}");
    let e = plan(vec![], &[], &["imgs".into()], &r).err().unwrap();
    assert!(matches!(e, GraphError::UnknownOutput { .. }), "{e}");
    // An output nobody in the list produces gets the registry's default producer.
    let p = plan(vec![], &[], &[], &r).unwrap();
    assert_eq!(p.added, ["output_0"]);
}
