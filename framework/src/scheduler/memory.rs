//! The memory a scene will need, estimated from its setup stages' plans before anything is
//! allocated, and the check against the limit (`--max-memory`, or what the machine has).

use super::{stage_error, Simulation};
use crate::error::Error;
use crate::stage::MemoryPlan;

impl Simulation {
    /// The most memory the run may need (bytes), checked before `init` allocates anything;
    /// `None`: no check. Default: the memory the machine has available (`MemAvailable`).
    pub fn set_max_memory(&mut self, bytes: Option<u64>) {
        self.max_memory = bytes;
        self.max_memory_source = "--max-memory";
    }

    /// The memory the scene will need, estimated from the setup stage's lattice and particle
    /// bound ([`Stage::setup_plan`](crate::Stage::setup_plan)), the fields' bytes per particle
    /// and the stages' bytes per cell, before anything is allocated.
    pub fn memory_plan(&self) -> Result<MemoryPlan, Error> {
        let mut cells = 0u64;
        let mut brick_cells = 0u64;
        let mut particles = 0u64;
        let mut scratch = 0u64;
        let mut setup_stage = None;
        for p in &self.plan.stages {
            let plan = p
                .stage
                .setup_plan_caught(&self.world)
                .map_err(|e| stage_error(&p.label(), e))?;
            if let Some(sp) = plan {
                let laid = sp.lattice.iter().fold(1u64, |a, &d| a.saturating_mul(d));
                cells = cells.max(laid);
                brick_cells = brick_cells.max(sp.brick_cells);
                particles = particles.saturating_add(sp.particles_max);
                scratch = scratch.max(sp.scratch_bytes);
                // Named in a refusal as the stage that lays the lattice down (a stage that
                // only adds particles, like a block of water, lays none).
                if laid > 0 {
                    setup_stage.get_or_insert_with(|| p.label());
                }
            }
        }
        let per_particle: u64 = self
            .store
            .specs()
            .iter()
            .map(|s| s.kind.bytes() as u64)
            .sum::<u64>()
            // ids, lattice cell, a copy made when the particle set changes
            + 8;
        // The lattice's map: u32 per cell of its allocated bricks, and the copy the store takes
        // of it; the brick table and its stamps: 12 bytes per brick of the domain. Stages' own
        // per-cell data follow the bricks too.
        let mut per_cell = 8;
        for p in &self.plan.stages {
            per_cell += p
                .stage
                .bytes_per_cell_caught()
                .map_err(|e| stage_error(&p.label(), e))?;
        }
        let bytes = brick_cells
            .saturating_mul(per_cell)
            .saturating_add(cells.div_ceil(crate::lattice::BRICK_CELLS as u64) * 12)
            .saturating_add(particles.saturating_mul(per_particle).saturating_mul(2))
            .saturating_add(scratch);
        Ok(MemoryPlan {
            bytes,
            cells,
            brick_cells,
            particles,
            setup_stage,
        })
    }

    pub(super) fn check_memory(&self) -> Result<(), Error> {
        let Some(limit) = self.max_memory else {
            return Ok(());
        };
        let m = self.memory_plan()?;
        if m.bytes <= limit {
            return Ok(());
        }
        let size = |b: u64| {
            if b >= 1 << 30 {
                format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
            } else {
                format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64)
            }
        };
        let knob = match &m.setup_stage {
            Some(s) => format!("use larger cells ({s}.cell) or a smaller domain, or "),
            None => String::new(),
        };
        Err(Error::Memory {
            file: self.scene_file.clone(),
            message: format!(
                "the scene needs about {} ({} lattice cells, {} of them in bricks that can hold ice; up to {} particles) but {} may be used ({}); {knob}raise --max-memory",
                size(m.bytes),
                m.cells,
                m.brick_cells,
                m.particles,
                size(limit),
                self.max_memory_source,
            ),
        })
    }
}

/// The memory available to a new process (`MemAvailable` of `/proc/meminfo`), bytes; `None`
/// where that cannot be read.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}
