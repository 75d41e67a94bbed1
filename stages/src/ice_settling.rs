//! Ice settling: the paper keeps the ice static (Sec. 3), so an object whose contact with the
//! floor melts away would hang in the air. This stage finds the connected pieces of ice (face
//! neighbours on the lattice) and lets each piece that rests on nothing drop, whole and
//! rigidly, by whole voxels until it rests on a floor or table, on other ice, or on the
//! bottom of the lattice. A piece frozen to a ceiling stays (icicles). A fall of a few voxels
//! lasts about one frame (3 mm in 25 ms), so the drop completes within the step. The potential
//! energy released (m g h, about 1e-7 of the latent heat involved) is not turned into heat.

use std::collections::HashMap;

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::FACES;
use icemelt_framework::scene::Plane;
use icemelt_framework::{
    Activity, Key, Lattice, ParamDoc, Rate, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

use crate::exposure::{classify_with, face_on_plane};
use crate::fields::*;

/// Ledger key: voxel layers dropped by settling ice pieces (one per piece and voxel fallen).
pub const SETTLED_VOXELS: &str = "ice_settled_voxels";

/// Drops unsupported pieces of ice onto what lies below them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IceSettling {
    /// Lattice particles at the last check (nothing can have come loose while it is unchanged).
    #[serde(skip)]
    checked: Option<usize>,
}

impl StageType for IceSettling {
    const NAME: &'static str = "IceSettling";
    const SUMMARY: &'static str =
        "unsupported pieces of ice drop rigidly onto the floor, a table or other ice (the paper's ice is static)";
    const PARAMS: &'static [ParamDoc] = &[];
}

const DOWN: IVec3 = IVec3::NEG_Y;

/// Connected pieces of the lattice's ice, by face adjacency; each piece lists its particle
/// indices in discovery order (deterministic: seeds in index order, breadth first).
pub fn pieces(lat: &Lattice, cells: &[Option<IVec3>]) -> Vec<Vec<usize>> {
    let mut label = vec![usize::MAX; cells.len()];
    let mut out: Vec<Vec<usize>> = vec![];
    for seed in 0..cells.len() {
        if cells[seed].is_none() || label[seed] != usize::MAX {
            continue;
        }
        let id = out.len();
        label[seed] = id;
        let mut piece = vec![seed];
        let mut head = 0;
        while head < piece.len() {
            let c = cells[piece[head]].expect("lattice particle");
            head += 1;
            for d in FACES {
                if let Some(q) = lat.at(c + d).map(|q| q as usize) {
                    if label[q] == usize::MAX {
                        label[q] = id;
                        piece.push(q);
                    }
                }
            }
        }
        out.push(piece);
    }
    out
}

/// How many voxels a piece (cells `piece`) can fall: the largest `d` such that every cell it
/// would pass into is inside the lattice and free (`free`), stopping where a cell's bottom face
/// rests on an upward plane. Zero when it rests on something, or when it is frozen to a ceiling.
pub fn drop_distance(
    lat: &Lattice,
    piece: &[IVec3],
    planes: &[Plane],
    free: impl Fn(IVec3) -> bool,
) -> i32 {
    let cells: std::collections::HashSet<IVec3> = piece.iter().copied().collect();
    if piece
        .iter()
        .any(|&c| face_on_plane(lat, c, IVec3::Y, planes))
    {
        return 0; // frozen to a ceiling
    }
    let bottoms: Vec<IVec3> = piece
        .iter()
        .copied()
        .filter(|&c| !cells.contains(&(c + DOWN)))
        .collect();
    let mut d = 0;
    loop {
        let can_fall = bottoms.iter().all(|&c| {
            let at = c + DOWN * d;
            !face_on_plane(lat, at, DOWN, planes)
                && lat.linear(at + DOWN).is_some()
                && free(at + DOWN)
        });
        if !can_fall {
            return d;
        }
        d += 1;
    }
}

#[typetag::serde]
impl Stage for IceSettling {
    fn info(&self) -> StageInfo {
        StageInfo::new("phase transition")
            .effect("settling")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .write_key(Key::Particles)
            .updates(&[POSITION.name, OPEN_FACES.name, AIR_FACES.name])
            .fields(&[POSITION, OPEN_FACES, AIR_FACES])
    }

    fn save_state(&self) -> Result<Vec<u8>, StageError> {
        icemelt_framework::checkpoint::encode(&self.checked)
    }

    fn load_state(&mut self, state: &[u8]) -> Result<(), StageError> {
        self.checked = icemelt_framework::checkpoint::decode(state)?;
        Ok(())
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        let placed = ctx.lattice().ok().flatten().map(|l| l.occupied_count());
        if placed.is_some() && placed == self.checked {
            Activity::Skip("no ice removed since the last check")
        } else {
            Activity::Run
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("IceSettling needs the ice lattice".into()))?;
        let planes = ctx.scene().planes.clone();
        let cells: Vec<Option<IVec3>> = (0..ctx.len())
            .map(|p| ctx.cell_of(p))
            .collect::<Result<_, _>>()?;
        self.checked = Some(lat.occupied_count());
        let mut pieces = pieces(lat, &cells);
        // Lowest pieces first, so that a piece can come to rest on one that has just settled.
        let lowest = |piece: &Vec<usize>| {
            piece
                .iter()
                .map(|&p| cells[p].expect("lattice particle").y)
                .min()
                .unwrap_or(0)
        };
        pieces.sort_by_key(|piece| (lowest(piece), piece[0]));
        // Cells whose occupancy changes: Some(p) = now holds p, None = now empty.
        let mut moved: HashMap<IVec3, Option<usize>> = HashMap::new();
        let mut moves: Vec<(usize, IVec3, i32)> = vec![];
        let mut layers = 0.0;
        for piece in &pieces {
            let own: Vec<IVec3> = piece.iter().map(|&p| cells[p].expect("cell")).collect();
            let mine: std::collections::HashSet<usize> = piece.iter().copied().collect();
            let free = |c: IVec3| match moved.get(&c) {
                Some(Some(q)) => mine.contains(q),
                Some(None) => true,
                None => lat.at(c).is_none_or(|q| mine.contains(&(q as usize))),
            };
            let d = drop_distance(lat, &own, &planes, free);
            if d == 0 {
                continue;
            }
            layers += d as f64;
            for &c in &own {
                moved.entry(c).or_insert(None);
            }
            for (&p, &c) in piece.iter().zip(&own) {
                moved.insert(c + DOWN * d, Some(p));
                moves.push((p, c + DOWN * d, d));
            }
        }
        if moves.is_empty() {
            return Ok(());
        }
        let filled = |c: IVec3| match moved.get(&c) {
            Some(o) => o.is_some(),
            None => lat.occupied(c),
        };
        // Re-classify every cell next to one whose occupancy changed.
        let mut touched: Vec<(usize, IVec3)> = vec![];
        for (&c, _) in moved.iter() {
            for d in FACES.iter().copied().chain([IVec3::ZERO]) {
                let n = c + d;
                let holder = match moved.get(&n) {
                    Some(o) => *o,
                    None => lat.at(n).map(|q| q as usize),
                };
                if let Some(q) = holder {
                    touched.push((q, n));
                }
            }
        }
        touched.sort_by_key(|t| t.0);
        touched.dedup();
        {
            let mut open = ctx.write::<u32>(OPEN_FACES.name)?;
            let mut air = ctx.write::<u32>(AIR_FACES.name)?;
            for &(q, c) in &touched {
                (open[q], air[q]) = classify_with(lat, c, &planes, filled);
            }
            let spacing = lat.spacing;
            let mut pos = ctx.write::<Vec3>(POSITION.name)?;
            for &(p, _, d) in &moves {
                pos[p].y -= d as f32 * spacing;
            }
        }
        for (p, c, _) in moves {
            ctx.relocate(p, c)?;
        }
        ctx.ledger_add(SETTLED_VOXELS, layers);
        Ok(())
    }
}
