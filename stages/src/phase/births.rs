//! Where water particles are born: the paper's Fig. 6 as numbers. The virtual-water method
//! lets melt water run down and leave the ice where it meets the floor; the direct conversion
//! of [IUDN10] makes water wherever ice melts, on every face. Emission stages count each birth
//! in the run ledger, and whether it lies within one voxel above a floor or table (an
//! upward-facing plane under the point); the diagnostics put both totals in the report.

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::{Facing, Plane};
use icemelt_framework::{StageCtx, StageError, Value};

use crate::baseline::direct_conversion::sub_positions;
use crate::phase::water_emission::WATER_BIRTH_TEMPERATURE;
use crate::support::compensated;
use crate::support::constants::C_WATER;
use crate::support::fields::*;

/// Ledger key: water particles created so far.
pub const WATER_BORN: &str = "water_particles_born";
/// Ledger key: water particles created within one voxel above a floor or table.
pub const WATER_BORN_AT_FLOOR: &str = "water_particles_born_at_floor";

/// Whether `x` (m) lies within `spacing` (m) above an upward-facing plane whose extent covers it.
pub fn at_floor(planes: &[Plane], x: Vec3, spacing: f32) -> bool {
    planes.iter().any(|p| {
        let covers = p
            .rect
            .is_none_or(|(lo, hi)| x.x >= lo.x && x.x <= hi.x && x.z >= lo.y && x.z <= hi.y);
        let above = x.y - p.height;
        p.facing == Facing::Up && covers && (0.0..=spacing).contains(&above)
    })
}

/// Counts the births at `positions` (m) in the ledger; `spacing` is the lattice spacing, m.
pub fn record(ctx: &mut StageCtx<'_>, spacing: f32, positions: impl IntoIterator<Item = Vec3>) {
    let (mut all, mut low) = (0u64, 0u64);
    for x in positions {
        all += 1;
        if at_floor(&ctx.world().planes, x, spacing) {
            low += 1;
        }
    }
    if all > 0 {
        ctx.ledger_add(WATER_BORN, all as f64);
        ctx.ledger_add(WATER_BORN_AT_FLOOR, low as f64);
    }
}

/// Turns melt water into `n` water particles at rest on the sub-grid of the voxel centred at
/// `centre` ([`sub_positions`]; `spacing` in m): `mass` kg shared evenly, warmed from the birth
/// temperature by `excess` J (heat beyond the latent heat). Returns their positions, for
/// [`record`].
pub fn spawn_at_rest(
    ctx: &mut StageCtx<'_>,
    centre: Vec3,
    spacing: f32,
    n: u32,
    mass: f64,
    excess: f64,
) -> Result<Vec<Vec3>, StageError> {
    let m = (mass / n as f64) as f32;
    let (mut t, mut t_lo) = (0.0f32, 0.0f32);
    let tm = WATER_BIRTH_TEMPERATURE as f64;
    compensated::set(&mut t, &mut t_lo, tm + excess / (mass * C_WATER));
    let mut at = Vec::with_capacity(n as usize);
    for o in sub_positions(n) {
        let x = centre + o * spacing;
        at.push(x);
        ctx.spawn(
            vec![
                (POSITION.name, Value::Vec3(x)),
                (VELOCITY.name, Value::Vec3(Vec3::ZERO)),
                (MASS.name, Value::F32(m)),
                (PHASE.name, Value::U32(WATER)),
                (TEMPERATURE.name, Value::F32(t)),
                (TEMPERATURE_LO.name, Value::F32(t_lo)),
                (AGE.name, Value::F32(0.0)),
            ],
            None,
        )?;
    }
    Ok(at)
}

#[cfg(test)]
mod tests {
    use super::*;
    use icemelt_framework::glam::Vec2;

    fn plane(height: f32, facing: Facing, rect: Option<(Vec2, Vec2)>) -> Plane {
        Plane {
            name: "p".into(),
            height,
            facing,
            rect,
            temperature: None,
            contact_coefficient: 50.0,
            schedule: vec![],
        }
    }

    #[test]
    fn one_voxel_above_an_upward_plane_that_covers_the_point() {
        let s = 0.005;
        let floor = [plane(0.0, Facing::Up, None)];
        assert!(at_floor(&floor, Vec3::new(0.3, 0.0025, -1.0), s));
        assert!(!at_floor(&floor, Vec3::new(0.0, 0.0075, 0.0), s));
        assert!(!at_floor(&floor, Vec3::new(0.0, -0.001, 0.0), s));
        let table = [plane(
            0.1,
            Facing::Up,
            Some((Vec2::new(-0.1, -0.1), Vec2::new(0.1, 0.1))),
        )];
        assert!(at_floor(&table, Vec3::new(0.05, 0.103, 0.0), s));
        assert!(!at_floor(&table, Vec3::new(0.2, 0.103, 0.0), s));
        let ceiling = [plane(0.1, Facing::Down, None)];
        assert!(!at_floor(&ceiling, Vec3::new(0.0, 0.103, 0.0), s));
    }
}
