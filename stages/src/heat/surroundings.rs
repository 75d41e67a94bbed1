//! The linear heat exchanges with the surroundings booked in one step (air, warm planes:
//! `Q = g (T_s - T) dt` on a particle's exposed faces), handed by the stages that booked them
//! to an implicit conduction step. That step takes each exchange back out of its particle's
//! enthalpy and solves it together with the conduction inside the ice (backward Euler on
//! both, `conduction/implicit.rs`), booking the difference: the boundary is then coupled to
//! the interior within the step instead of being split from it, which at the lattice's own
//! time scale (`dt ~ dx^2 / alpha`, parabolic refinement) would leave an error at the
//! boundary cells that does not shrink with the step.
//!
//! A producer appends its exchanges; the first producer of a step (frame, substep) starts the
//! list afresh. A consumer uses the list only if it belongs to the current step. Planning runs
//! every producer of the resource before its consumer, whatever the scene's order.

use icemelt_framework::{StageCtx, StageError};

/// Resource name of [`Surroundings`].
pub const SURROUNDINGS: &str = "surroundings";

/// One particle's exchange with one surrounding body over the step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Exchange {
    /// Particle index.
    pub particle: u32,
    /// Conductance while the particle is below its melting point, W/K (through its half cell).
    pub g_below: f64,
    /// Conductance once it is at its melting point, W/K.
    pub g_at: f64,
    /// The surroundings' temperature, K.
    pub temperature: f64,
    /// Heat the producer deposited, J (taken back out by the consumer).
    pub heat: f64,
}

/// The exchanges of one step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Surroundings {
    /// (frame, substep) the exchanges belong to.
    pub step: (u32, u32),
    /// In booking order.
    pub exchanges: Vec<Exchange>,
}

/// Appends a producer's exchanges for the current step.
pub fn book(ctx: &StageCtx<'_>, exchanges: Vec<Exchange>) -> Result<(), StageError> {
    let step = (ctx.time().frame, ctx.time().substep);
    if ctx.has_resource(SURROUNDINGS) {
        let mut s = ctx.resource_mut::<Surroundings>(SURROUNDINGS)?;
        if s.step != step {
            s.step = step;
            s.exchanges.clear();
        }
        s.exchanges.extend(exchanges);
        Ok(())
    } else {
        ctx.set_resource(SURROUNDINGS, Surroundings { step, exchanges })
    }
}

/// The current step's exchanges (empty when none was booked this step).
pub fn this_step(ctx: &StageCtx<'_>) -> Result<Vec<Exchange>, StageError> {
    let step = (ctx.time().frame, ctx.time().substep);
    if !ctx.has_resource(SURROUNDINGS) {
        return Ok(vec![]);
    }
    let s = ctx.resource::<Surroundings>(SURROUNDINGS)?;
    Ok(if s.step == step {
        s.exchanges.clone()
    } else {
        vec![]
    })
}
