//! Ice-water interaction (IUDN10's "springs", as transcribed by re-implementations; method.md
//! Sec. 6): water particle i is pulled by `sum_j k (x_j - x_i) / |x_j - x_i|^2` over nearby
//! ice and water particles, with k_ice > k_water so water wets ice. Strengths are given as the
//! pull at one voxel's distance in units of g, so they do not change with the resolution. Ice
//! feels nothing (the paper's ice is static). Written to `external_acceleration`, which the
//! fluid solver applies.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::fields::*;
use crate::neighbours::Grid;

/// Attraction of water particles to ice and to each other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IceWaterAttraction {
    /// Pull of one ice particle at one voxel's distance, in units of |g|.
    pub ice_strength: f32,
    /// Pull of one water particle at one voxel's distance, in units of |g| (less than ice).
    pub water_strength: f32,
    /// Interaction radius, in voxels.
    pub radius: f32,
}

impl Default for IceWaterAttraction {
    fn default() -> Self {
        IceWaterAttraction {
            ice_strength: 0.6,
            water_strength: 0.1,
            radius: 1.5,
        }
    }
}

impl StageType for IceWaterAttraction {
    const NAME: &'static str = "IceWaterAttraction";
    const SUMMARY: &'static str =
        "water is pulled to ice (k_ice) and to water (k_water < k_ice), IUDN10 springs";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc {
            name: "ice_strength",
            unit: "g",
            doc: "pull of one ice particle at one voxel, [0, 100]",
        },
        ParamDoc {
            name: "water_strength",
            unit: "g",
            doc: "pull of one water particle at one voxel, [0, 100]",
        },
        ParamDoc {
            name: "radius",
            unit: "voxels",
            doc: "interaction radius, [0.5, 3]",
        },
    ];
}

#[typetag::serde]
impl Stage for IceWaterAttraction {
    fn info(&self) -> StageInfo {
        StageInfo::new("motion of particles")
            .effect("drops")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[PHASE.name, POSITION.name])
            .writes(&[EXTERNAL_ACCEL.name])
            .fields(&[PHASE, POSITION, EXTERNAL_ACCEL])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.range("ice_strength", self.ice_strength as f64, 0.0, 100.0, "g");
        c.range(
            "water_strength",
            self.water_strength as f64,
            0.0,
            100.0,
            "g",
        );
        c.range("radius", self.radius as f64, 0.5, 3.0, "voxels");
        if self.water_strength > self.ice_strength {
            c.fail(
                "water_strength",
                format!(
                    "must not exceed ice_strength ({}) so that water wets ice",
                    self.ice_strength
                ),
            );
        }
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        match ctx.read::<u32>(PHASE.name) {
            Ok(ph) if !ph.contains(&WATER) => Activity::Skip("no water particles"),
            _ => Activity::Run,
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let scene = ctx.scene();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("IceWaterAttraction needs the ice lattice".into()))?;
        let dx = lat.spacing;
        let r = self.radius * dx;
        let gmag = scene.gravity.length().max(1e-6);
        let (k_ice, k_water) = (
            self.ice_strength * gmag * dx,
            self.water_strength * gmag * dx,
        );
        let reach = self.radius.ceil() as i32;
        let (phase_col, pos_col) = (
            ctx.read::<u32>(PHASE.name)?,
            ctx.read::<Vec3>(POSITION.name)?,
        );
        let (phase, pos): (&[u32], &[Vec3]) = (&phase_col, &pos_col);
        let water: Vec<usize> = (0..phase.len()).filter(|&i| phase[i] == WATER).collect();
        let wx: Vec<Vec3> = water.iter().map(|&i| pos[i]).collect();
        let grid = Grid::build(&wx, scene.domain.min, scene.domain.max, r);
        let floor_d2 = (0.5 * dx) * (0.5 * dx);
        let acc: Vec<Vec3> = (0..water.len())
            .into_par_iter()
            .map(|k| {
                let xi = wx[k];
                let mut a = Vec3::ZERO;
                let c = lat.cell_of_point(xi);
                for dz in -reach..=reach {
                    for dy in -reach..=reach {
                        for dxx in -reach..=reach {
                            if let Some(j) = lat.at(c + IVec3::new(dxx, dy, dz)) {
                                let d = pos[j as usize] - xi;
                                let d2 = d.length_squared();
                                if d2 < r * r {
                                    a += k_ice * d / d2.max(floor_d2);
                                }
                            }
                        }
                    }
                }
                grid.for_near(xi, |j| {
                    if j as usize == k {
                        return;
                    }
                    let d = wx[j as usize] - xi;
                    let d2 = d.length_squared();
                    if d2 < r * r {
                        a += k_water * d / d2.max(floor_d2);
                    }
                });
                a
            })
            .collect();
        drop((phase_col, pos_col));

        let mut ext = ctx.write::<Vec3>(EXTERNAL_ACCEL.name)?;
        for (k, &i) in water.iter().enumerate() {
            ext[i] = acc[k];
        }
        Ok(())
    }
}
