//! Ice settling: the paper keeps the ice static (Sec. 3), so an object whose contact with the
//! floor melts away would hang in the air. This stage finds the connected pieces of ice (face
//! neighbours on the lattice) and lets each piece that rests on nothing drop, whole and
//! rigidly, by whole voxels until it rests on a floor or table, on other ice, or on the
//! bottom of the lattice. A piece frozen to a ceiling stays (icicles). A fall of a few voxels
//! lasts about one frame (3 mm in 25 ms), so the drop completes within the step. The potential
//! energy released (m g h, about 1e-7 of the latent heat involved) is not turned into heat.

use std::collections::HashMap;

use icemelt_framework::glam::IVec3;
use icemelt_framework::lattice::FACES;
use icemelt_framework::scene::Plane;
use icemelt_framework::{
    Activity, Key, Lattice, ParamDoc, Rate, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

use crate::setup::exposure::{classify_with, face_on_plane};
use crate::support::fields::*;

/// Ledger key: voxel layers dropped by settling ice pieces (one per piece and voxel fallen).
pub const SETTLED_VOXELS: &str = "ice_settled_voxels";

/// Drops unsupported pieces of ice onto what lies below them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IceSettling {
    /// Lattice particles at the last check (nothing can have come loose while it is unchanged).
    #[serde(skip)]
    checked: Option<usize>,
    /// The occupied linear cells at the last check (in particle order), to find the cells emptied
    /// since (`None`: check the whole lattice next time).
    #[serde(skip)]
    last_cells: Option<Vec<u32>>,
}

impl StageType for IceSettling {
    const NAME: &'static str = "IceSettling";
    const SUMMARY: &'static str =
        "unsupported pieces of ice drop rigidly onto the floor, a table or other ice (the paper's ice is static)";
    const PARAMS: &'static [ParamDoc] = &[];
}

const DOWN: IVec3 = IVec3::NEG_Y;

/// Connected pieces of the lattice's ice, by face adjacency; each piece lists its particle
/// indices in discovery order (deterministic: seeds in index order, breadth first). Also
/// returns each particle's piece (`usize::MAX` off the lattice).
pub fn pieces(lat: &Lattice, cells: &[Option<IVec3>]) -> (Vec<Vec<usize>>, Vec<usize>) {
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
            // The six face neighbours, in FACES order.
            for d in FACES {
                if let Some(q) = lat.at(c + d) {
                    if label[q as usize] == usize::MAX {
                        label[q as usize] = id;
                        piece.push(q as usize);
                    }
                }
            }
        }
        out.push(piece);
    }
    (out, label)
}

/// Whether emptying the cells `removed` (linear indices, one at a time in this order, from
/// the occupancy in which all of them were still filled) can neither split a piece of ice
/// nor take away the last thing one rests on: for each cell, its filled face neighbours are
/// still connected to one another within its 3x3x3 block (then every path through it has a
/// way round), and if it was a support (on a floor or table, on the lattice's bottom, or
/// frozen to a ceiling) another support is among the cells that joined them in the block.
/// A cell that fails this in its 3x3x3 block is tried again in its 7x7x7 block (any block
/// proves it: the paths round it found there exist in the whole lattice). `filled` tells the
/// current occupancy. False means: check the whole lattice.
pub fn removal_is_harmless(
    lat: &Lattice,
    removed: &[u32],
    planes: &[Plane],
    filled: impl Fn(IVec3) -> bool,
) -> bool {
    let later: std::collections::HashSet<IVec3> = removed.iter().map(|&l| lat.coords(l)).collect();
    let mut later = later;
    for &l in removed {
        let r = lat.coords(l);
        later.remove(&r);
        let occ = |c: IVec3| c != r && (filled(c) || later.contains(&c));
        // What stops a piece falling in `drop_distance`: a cell frozen to a ceiling, or a
        // bottom cell on the lattice's floor or on an upward plane.
        let supports = |c: IVec3| {
            face_on_plane(lat, c, IVec3::Y, planes)
                || (!occ(c + DOWN) && (c.y == 0 || face_on_plane(lat, c, DOWN, planes)))
        };
        let was_support = r.y == 0
            || face_on_plane(lat, r, DOWN, planes)
            || face_on_plane(lat, r, IVec3::Y, planes);
        let near: Vec<IVec3> = FACES.iter().map(|&d| r + d).filter(|&c| occ(c)).collect();
        if near.is_empty() || (near.len() == 1 && !was_support) {
            continue;
        }
        let joined = |radius: i32| {
            // Face-connected search inside the block from the first neighbour, with a mark
            // per cell of the block.
            let side = 2 * radius + 1;
            let slot = |c: IVec3| {
                let o = c - r + IVec3::splat(radius);
                (o.x + side * (o.y + side * o.z)) as usize
            };
            let inside = |c: IVec3| (c - r).abs().max_element() <= radius;
            let mut mark = vec![false; (side * side * side) as usize];
            let mut seen = vec![near[0]];
            mark[slot(near[0])] = true;
            let mut head = 0;
            while head < seen.len() {
                let c = seen[head];
                head += 1;
                for d in FACES {
                    let n = c + d;
                    if inside(n) && !mark[slot(n)] && occ(n) {
                        mark[slot(n)] = true;
                        seen.push(n);
                    }
                }
            }
            near.iter().all(|&c| mark[slot(c)])
                && (!was_support || seen.iter().any(|&c| supports(c)))
        };
        if !joined(1) && !joined(3) {
            return false;
        }
    }
    true
}

/// How many voxels a piece (cells `piece`, `in_piece` telling its cells) can fall: the
/// largest `d` such that every cell it would pass into is inside the lattice and free
/// (`free`), stopping where a cell's bottom face rests on an upward plane. Zero when it rests
/// on something, or when it is frozen to a ceiling.
pub fn drop_distance(
    lat: &Lattice,
    piece: &[IVec3],
    planes: &[Plane],
    in_piece: impl Fn(IVec3) -> bool,
    free: impl Fn(IVec3) -> bool,
) -> i32 {
    if piece
        .iter()
        .any(|&c| face_on_plane(lat, c, IVec3::Y, planes))
    {
        return 0; // frozen to a ceiling
    }
    let bottoms: Vec<IVec3> = piece
        .iter()
        .copied()
        .filter(|&c| !in_piece(c + DOWN))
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
            .requires(
                crate::setup::voxelize::LATTICE,
                crate::setup::voxelize::LATTICE_HINT,
            )
            .effect("settling")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .write_key(Key::Particles)
            .updates(&[&POSITION, &OPEN_FACES, &AIR_FACES])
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
        let planes = ctx.world().planes.clone();
        let none = icemelt_framework::lattice::NONE;
        self.checked = Some(lat.occupied_count());
        if let Some(mut cells) = self.last_cells.take() {
            // Only cells emptied since the last check can let ice loose (a cell filled since
            // then, which only settling does, asks for the whole check). The cells are kept
            // in particle order, which is nearly the lattice's (voxelised in linear order),
            // so this reads its bricks nearly in order.
            let mut removed: Vec<u32> = vec![];
            cells.retain(|&l| {
                let gone = lat.get_linear(l) == none;
                if gone {
                    removed.push(l);
                }
                !gone
            });
            let added = lat.occupied_count() != cells.len();
            if !added && removal_is_harmless(lat, &removed, &planes, |c| lat.occupied(c)) {
                self.last_cells = Some(cells);
                return Ok(());
            }
        }
        self.last_cells = Some(
            ctx.cell_indices()?
                .iter()
                .copied()
                .filter(|&l| l != none)
                .collect(),
        );
        let cells: Vec<Option<IVec3>> = ctx.cells()?;
        let (mut pieces, label) = pieces(lat, &cells);
        // Lowest pieces first, so that a piece can come to rest on one that has just settled.
        let lowest = |piece: &Vec<usize>| {
            piece
                .iter()
                .map(|&p| cells[p].expect("lattice particle").y)
                .min()
                .unwrap_or(0)
        };
        pieces.sort_by_cached_key(|piece| (lowest(piece), piece[0]));
        // Cells whose occupancy changes: Some(p) = now holds p, None = now empty.
        let mut moved: HashMap<IVec3, Option<usize>> = HashMap::new();
        let mut moves: Vec<(usize, IVec3, i32)> = vec![];
        let mut layers = 0.0;
        for piece in &pieces {
            let own: Vec<IVec3> = piece.iter().map(|&p| cells[p].expect("cell")).collect();
            let id = label[piece[0]];
            let in_piece = |c: IVec3| lat.at(c).is_some_and(|q| label[q as usize] == id);
            let free = |c: IVec3| match moved.get(&c) {
                Some(Some(q)) => label[*q] == id,
                Some(None) => true,
                None => lat.at(c).is_none_or(|q| label[q as usize] == id),
            };
            let d = drop_distance(lat, &own, &planes, in_piece, free);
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
            let mut open = ctx.write(&OPEN_FACES)?;
            let mut air = ctx.write(&AIR_FACES)?;
            for &(q, c) in &touched {
                (open[q], air[q]) = classify_with(lat, c, &planes, filled);
            }
            let spacing = lat.spacing;
            let mut pos = ctx.write(&POSITION)?;
            for &(p, _, d) in &moves {
                pos[p].y -= d as f32 * spacing;
            }
        }
        // The relocations apply after this stage; the pieces moved now rest, so the next
        // check starts from the occupancy they leave.
        let mut after: Vec<u32> = ctx.cell_indices()?.to_vec();
        for &(p, c, _) in &moves {
            after[p] = lat.linear(c).unwrap_or(none);
        }
        self.last_cells = Some(after.into_iter().filter(|&l| l != none).collect());
        for (p, c, _) in moves {
            ctx.relocate(p, c)?;
        }
        ctx.ledger_add(SETTLED_VOXELS, layers);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use icemelt_framework::glam::{Vec2, Vec3};
    use icemelt_framework::scene::Facing;
    use proptest::prelude::*;
    use std::collections::HashSet;

    /// Face-connected pieces of `filled`, each sorted.
    fn pieces_of(filled: &HashSet<IVec3>) -> Vec<Vec<IVec3>> {
        let mut cells: Vec<IVec3> = filled.iter().copied().collect();
        cells.sort_by_key(|c| (c.z, c.y, c.x));
        let mut seen: HashSet<IVec3> = HashSet::new();
        let mut out = vec![];
        for &c in &cells {
            if !seen.insert(c) {
                continue;
            }
            let mut piece = vec![c];
            let mut head = 0;
            while head < piece.len() {
                let q = piece[head];
                head += 1;
                for d in FACES {
                    if filled.contains(&(q + d)) && seen.insert(q + d) {
                        piece.push(q + d);
                    }
                }
            }
            out.push(piece);
        }
        out
    }

    fn fall(lat: &Lattice, piece: &[IVec3], planes: &[Plane], filled: &HashSet<IVec3>) -> i32 {
        let own: HashSet<IVec3> = piece.iter().copied().collect();
        drop_distance(
            lat,
            piece,
            planes,
            |c| own.contains(&c),
            |c| !filled.contains(&c) || own.contains(&c),
        )
    }

    proptest! {
        /// Whatever the block check calls harmless leaves every piece resting on something,
        /// if every piece did before: the skipped whole-lattice check would have moved nothing.
        #[test]
        fn a_removal_called_harmless_leaves_every_piece_supported(
            bits in proptest::collection::vec(proptest::bool::weighted(0.6), 125),
            picks in proptest::collection::vec(0usize..125, 1..8),
            ceiling in any::<bool>(),
        ) {
            let lat = Lattice::new([5, 5, 5], Vec3::ZERO, 1.0);
            let plane = |height, facing, rect| Plane {
                name: String::new(),
                height,
                facing,
                rect,
                temperature: None,
                contact_coefficient: 0.0,
                schedule: vec![],
            };
            // A table under part of the lattice, and perhaps a ceiling on top.
            let mut planes = vec![plane(2.0, Facing::Up, Some((Vec2::ZERO, Vec2::new(2.0, 2.0))))];
            if ceiling {
                planes.push(plane(5.0, Facing::Down, None));
            }
            let mut filled: HashSet<IVec3> = (0..125u32)
                .filter(|&l| bits[l as usize])
                .map(|l| lat.coords(l))
                .collect();
            // Start from a settled state: drop the pieces that would fall.
            for piece in pieces_of(&filled.clone()) {
                if fall(&lat, &piece, &planes, &filled) > 0 {
                    for c in piece {
                        filled.remove(&c);
                    }
                }
            }
            let mut removed: Vec<u32> = vec![];
            for &l in &picks {
                if filled.contains(&lat.coords(l as u32)) && !removed.contains(&(l as u32)) {
                    removed.push(l as u32);
                }
            }
            let after: HashSet<IVec3> = filled
                .iter()
                .copied()
                .filter(|c| !removed.iter().any(|&l| lat.coords(l) == *c))
                .collect();
            if removal_is_harmless(&lat, &removed, &planes, |c| after.contains(&c)) {
                for piece in pieces_of(&after) {
                    prop_assert_eq!(fall(&lat, &piece, &planes, &after), 0, "{:?} falls", piece);
                }
            }
        }
    }

    fn lattice() -> Lattice {
        Lattice::new([6, 6, 6], Vec3::ZERO, 1.0)
    }

    fn check(cells: &[IVec3], removed: &[IVec3]) -> bool {
        let lat = lattice();
        let left: HashSet<IVec3> = cells
            .iter()
            .copied()
            .filter(|c| !removed.contains(c))
            .collect();
        let removed: Vec<u32> = removed.iter().map(|&c| lat.linear(c).unwrap()).collect();
        removal_is_harmless(&lat, &removed, &[], |c| left.contains(&c))
    }

    #[test]
    fn cutting_a_bar_is_harmful_and_trimming_a_slab_is_not() {
        let bar: Vec<IVec3> = (0..5).map(|x| IVec3::new(x, 2, 2)).collect();
        // The middle of a bar splits it; its end does not.
        assert!(!check(&bar, &[IVec3::new(2, 2, 2)]));
        assert!(check(&bar, &[IVec3::new(4, 2, 2)]));
        // Two neighbours removed at once each look like ends, together they cut the bar.
        assert!(!check(&bar, &[IVec3::new(2, 2, 2), IVec3::new(3, 2, 2)]));
        // A slab's corner: its two neighbours stay joined through the cell between them.
        let slab: Vec<IVec3> = (1..4)
            .flat_map(|x| (1..4).map(move |z| IVec3::new(x, 2, z)))
            .collect();
        assert!(check(&slab, &[IVec3::new(1, 2, 1)]));
        // The centre of a 3x3 slab: its four neighbours are joined round the ring.
        assert!(check(&slab, &[IVec3::new(2, 2, 2)]));
        // A cell on the lattice's bottom may be what a piece rests on: the foot of a column
        // is, the end of a bar lying on the bottom is not (its neighbour lies there too).
        let column: Vec<IVec3> = (0..4).map(|y| IVec3::new(2, y, 2)).collect();
        assert!(!check(&column, &[IVec3::new(2, 0, 2)]));
        let low: Vec<IVec3> = (0..3).map(|x| IVec3::new(x, 0, 2)).collect();
        assert!(check(&low, &[IVec3::new(2, 0, 2)]));
        // A bench on a two-cell foot and a one-cell foot: losing half of the wide foot is
        // harmless; losing all of it is not known from the block (the far foot is out of
        // sight), so the whole lattice is checked.
        let bench: Vec<IVec3> = (0..5)
            .map(|x| IVec3::new(x, 1, 2))
            .chain([
                IVec3::new(0, 0, 2),
                IVec3::new(1, 0, 2),
                IVec3::new(4, 0, 2),
            ])
            .collect();
        assert!(check(&bench, &[IVec3::new(1, 0, 2)]));
        assert!(!check(&bench, &[IVec3::new(1, 0, 2), IVec3::new(0, 0, 2)]));
    }
}
