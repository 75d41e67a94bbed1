//! From a scene's stage list to an ordered, pruned plan.
//!
//! 1. Stages whose effect is off, and output stages whose output is not requested, are
//!    dropped. Requested outputs with no stage in the list get the registry's default producer.
//! 2. Liveness: output stages are the roots; a stage stays only if something live reads what
//!    it writes. Everything else is dropped, with the reason.
//! 3. Order: particle fields are state carried from step to step, so hazards on them (read
//!    after write, write after read, write after write) become edges in scene order; resources
//!    are per-step products, so every producer runs before every consumer whatever the scene
//!    order. The plan is the topological order that keeps scene order where stages are
//!    independent; a cycle is an error naming its stages.

use std::collections::{BTreeSet, BinaryHeap};

use crate::error::GraphError;
use crate::registry::{Origin, Registry};
use crate::stage::{Key, Stage, StageInfo};

/// The output that is always produced: the run report (diagnostics and timings).
pub const REPORT: &str = "report";

/// A stage kept for the run.
pub struct Planned {
    /// Position in the scene's stage list (auto-added producers come after the list).
    pub index: usize,
    /// Stage name.
    pub name: String,
    /// Declared info.
    pub info: StageInfo,
    /// The stage.
    pub stage: Box<dyn Stage>,
    /// Where its type comes from (built-in, framework, a plugin).
    pub origin: Origin,
}

impl Planned {
    /// The stage's name, with its plugin when it comes from one (for messages).
    pub fn label(&self) -> String {
        label(&self.name, &self.origin)
    }
}

/// A stage's name in messages: with its plugin, if it comes from one.
fn label(name: &str, origin: &Origin) -> String {
    match origin {
        Origin::Plugin(p) => format!("{name} (plugin {p})"),
        _ => name.to_string(),
    }
}

/// A stage removed before the run, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct Dropped {
    /// Position in the scene's stage list.
    pub index: usize,
    /// Stage name.
    pub name: String,
    /// Why.
    pub reason: String,
}

/// An ordering edge and its cause.
#[derive(Clone, Debug, PartialEq)]
pub struct Edge {
    /// Index into [`Plan::stages`] of the earlier stage.
    pub from: usize,
    /// Index into [`Plan::stages`] of the later stage.
    pub to: usize,
    /// The data that orders them.
    pub via: Key,
}

/// The ordered, pruned stages of a run.
pub struct Plan {
    /// Stages in execution order.
    pub stages: Vec<Planned>,
    /// Stages removed, and why.
    pub dropped: Vec<Dropped>,
    /// Ordering edges (indices into `stages`).
    pub edges: Vec<Edge>,
    /// Names of producers added for requested outputs the list did not cover.
    pub added: Vec<String>,
}

fn conflict(a: &StageInfo, b: &StageInfo) -> Option<Key> {
    let state = |k: &Key| !matches!(k, Key::Resource(_));
    for w in a.writes.iter().filter(|k| state(k)) {
        if let Some(k) = b.reads.iter().chain(&b.writes).find(|k| k.overlaps(w)) {
            return Some(if matches!(w, Key::AllFields) {
                k.clone()
            } else {
                w.clone()
            });
        }
    }
    for r in a.reads.iter().filter(|k| state(k)) {
        if let Some(k) = b.writes.iter().find(|k| k.overlaps(r)) {
            return Some(if matches!(r, Key::AllFields) {
                k.clone()
            } else {
                r.clone()
            });
        }
    }
    None
}

/// Builds the plan. `effects` and `outputs` come from the scene; the report is always
/// requested.
pub fn plan(
    stages: Vec<Box<dyn Stage>>,
    effects: &[String],
    outputs: &[String],
    registry: &Registry,
) -> Result<Plan, GraphError> {
    let known_effects = registry.effects();
    for e in effects {
        if !known_effects.contains(&e.as_str()) {
            return Err(GraphError::UnknownEffect {
                name: e.clone(),
                known: known_effects.join(", "),
            });
        }
    }
    let known_outputs = registry.outputs();
    for o in outputs {
        if !known_outputs.contains(&o.as_str()) {
            return Err(GraphError::UnknownOutput {
                name: o.clone(),
                known: known_outputs.join(", "),
            });
        }
    }
    let mut wanted: BTreeSet<&str> = outputs.iter().map(String::as_str).collect();
    wanted.insert(REPORT);

    let mut dropped = Vec::new();
    let mut kept: Vec<Planned> = Vec::new();
    let n_listed = stages.len();
    for (index, stage) in stages.into_iter().enumerate() {
        let name = stage.typetag_name().to_string();
        let origin = registry
            .get(&name)
            .map(|e| e.origin.clone())
            .unwrap_or(Origin::Builtin);
        let info = stage.info_caught().map_err(|e| GraphError::Stage {
            stage: label(&name, &origin),
            message: e.to_string(),
        })?;
        if let Some(e) = info.effect.filter(|e| !effects.iter().any(|x| x == e)) {
            dropped.push(Dropped {
                index,
                name,
                reason: format!("effect '{e}' is off"),
            });
        } else if let Some(o) = info.output.filter(|o| !wanted.contains(o)) {
            dropped.push(Dropped {
                index,
                name,
                reason: format!("output '{o}' is not requested"),
            });
        } else {
            kept.push(Planned {
                index,
                name,
                info,
                stage,
                origin,
            });
        }
    }
    let mut added = Vec::new();
    for o in &wanted {
        if !kept.iter().any(|p| p.info.output == Some(o)) {
            let e = registry
                .default_producer(o)
                .ok_or_else(|| GraphError::NoProducer {
                    output: o.to_string(),
                    known: known_outputs.join(", "),
                })?;
            added.push(e.name.to_string());
            let stage = (e.make_default)();
            let info = stage.info_caught().map_err(|err| GraphError::Stage {
                stage: label(e.name, &e.origin),
                message: err.to_string(),
            })?;
            kept.push(Planned {
                index: n_listed + added.len() - 1,
                name: e.name.into(),
                info,
                stage,
                origin: e.origin.clone(),
            });
        }
    }

    // Liveness from the output roots.
    let mut live: Vec<bool> = kept.iter().map(|p| p.info.output.is_some()).collect();
    loop {
        let mut changed = false;
        for i in 0..kept.len() {
            if live[i] {
                continue;
            }
            let feeds = kept.iter().enumerate().any(|(j, q)| {
                j != i
                    && live[j]
                    && kept[i]
                        .info
                        .writes
                        .iter()
                        .any(|w| q.info.reads.iter().any(|r| r.overlaps(w)))
            });
            if feeds {
                live[i] = true;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let mut stages = Vec::new();
    for (p, l) in kept.into_iter().zip(live) {
        if l {
            stages.push(p);
        } else {
            let writes: Vec<String> = p.info.writes.iter().map(|k| k.to_string()).collect();
            let reason = if writes.is_empty() {
                "it writes nothing".to_string()
            } else {
                format!(
                    "what it writes ({}) is read by no live stage and no requested output",
                    writes.join(", ")
                )
            };
            dropped.push(Dropped {
                index: p.index,
                name: p.name,
                reason,
            });
        }
    }
    dropped.sort_by_key(|d| d.index);
    for st in &stages {
        for &(cap, hint) in &st.info.requires {
            if !stages.iter().any(|o| o.info.provides.contains(&cap)) {
                return Err(GraphError::Unprovided {
                    stage: st.name.clone(),
                    capability: cap.into(),
                    hint: hint.into(),
                });
            }
        }
    }

    // Ordering edges.
    let n = stages.len();
    let mut edges = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            if let Some(k) = conflict(&stages[i].info, &stages[j].info) {
                edges.push(Edge {
                    from: i,
                    to: j,
                    via: k,
                });
            }
        }
    }
    for (i, a) in stages.iter().enumerate() {
        for w in a
            .info
            .writes
            .iter()
            .filter(|k| matches!(k, Key::Resource(_)))
        {
            for (j, b) in stages.iter().enumerate() {
                if i == j {
                    continue;
                }
                let consumes = b.info.reads.contains(w) && !b.info.writes.contains(w);
                let co_producer_later = b.info.writes.contains(w) && j > i;
                if consumes || co_producer_later {
                    edges.push(Edge {
                        from: i,
                        to: j,
                        via: w.clone(),
                    });
                }
            }
        }
    }
    let order = topo_order(n, &edges).map_err(|cycle| {
        GraphError::Cycle(cycle.iter().map(|&i| stages[i].name.clone()).collect())
    })?;

    let mut slots: Vec<Option<Planned>> = stages.into_iter().map(Some).collect();
    let mut new_pos = vec![0; n];
    for (pos, &old) in order.iter().enumerate() {
        new_pos[old] = pos;
    }
    let stages: Vec<Planned> = order
        .iter()
        .map(|&i| slots[i].take().expect("each once"))
        .collect();
    let mut edges: Vec<Edge> = edges
        .into_iter()
        .map(|e| Edge {
            from: new_pos[e.from],
            to: new_pos[e.to],
            via: e.via,
        })
        .collect();
    edges.sort_by_key(|e| (e.from, e.to));

    edges.dedup_by(|a, b| a.from == b.from && a.to == b.to);
    Ok(Plan {
        stages,
        dropped,
        edges,
        added,
    })
}

/// Kahn's algorithm, smallest index first; on a cycle returns its nodes (closed: first = last).
fn topo_order(n: usize, edges: &[Edge]) -> Result<Vec<usize>, Vec<usize>> {
    let mut indeg = vec![0usize; n];
    let mut out: Vec<Vec<usize>> = vec![vec![]; n];
    for e in edges {
        out[e.from].push(e.to);
        indeg[e.to] += 1;
    }
    let mut ready: BinaryHeap<std::cmp::Reverse<usize>> = (0..n)
        .filter(|&i| indeg[i] == 0)
        .map(std::cmp::Reverse)
        .collect();
    let mut order = Vec::with_capacity(n);
    while let Some(std::cmp::Reverse(i)) = ready.pop() {
        order.push(i);
        for &j in &out[i] {
            indeg[j] -= 1;
            if indeg[j] == 0 {
                ready.push(std::cmp::Reverse(j));
            }
        }
    }
    if order.len() == n {
        return Ok(order);
    }
    // Walk backwards along unfinished edges until a node repeats.
    let left: Vec<bool> = (0..n).map(|i| indeg[i] > 0).collect();
    let start = (0..n).find(|&i| left[i]).expect("some node is left");
    let mut path = vec![start];
    let mut cur = start;
    loop {
        let prev = edges
            .iter()
            .find(|e| e.to == cur && left[e.from])
            .expect("a stuck node has a stuck predecessor")
            .from;
        if let Some(pos) = path.iter().position(|&p| p == prev) {
            let mut cycle: Vec<usize> = path[pos..].to_vec();
            cycle.reverse();
            let min = (0..cycle.len())
                .min_by_key(|&i| cycle[i])
                .expect("non-empty");
            cycle.rotate_left(min);
            cycle.push(cycle[0]);
            return Err(cycle);
        }
        path.push(prev);
        cur = prev;
    }
}
