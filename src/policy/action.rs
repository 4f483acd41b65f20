//! The eight actions of Eq. 6.
//!
//! In the MAP frame (x east, y north), independent of the vehicle's heading:
//!
//! | index | 0 | 1 | 2 | 3 | 4 | 5 | 6 | 7 |
//! |---|---|---|---|---|---|---|---|---|
//! | Eq. 6 move | `[1,-1,0]` | `[1,0,0]` | `[1,1,0]` | `[0,1,0]` | `[-1,1,0]` | `[-1,0,0]` | `[-1,-1,0]` | `[0,-1,0]` |
//! | bearing | -45° | 0° | 45° | 90° | 135° | 180° | -135° | -90° |
//!
//! Action `i` moves into sector `i` ([`crate::perception::sectors`]). *(ours)* The paper's moves
//! are grid steps, so the diagonals are √2 long, not 1: [`Action::delta`] keeps that (the noise
//! filter's 1.5 m threshold relies on the √2 bound), and the navigator scales it by its step
//! length.

use std::f64::consts::FRAC_PI_4;

/// Number of actions.
pub const ACTIONS: usize = 8;

const DELTAS: [(f64, f64); ACTIONS] = [
    (1.0, -1.0),
    (1.0, 0.0),
    (1.0, 1.0),
    (0.0, 1.0),
    (-1.0, 1.0),
    (-1.0, 0.0),
    (-1.0, -1.0),
    (0.0, -1.0),
];

/// One of the eight moves; the inner index is always `< 8`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Action(u8);

impl Action {
    /// All actions in index order.
    pub const ALL: [Action; ACTIONS] = [
        Action(0),
        Action(1),
        Action(2),
        Action(3),
        Action(4),
        Action(5),
        Action(6),
        Action(7),
    ];

    /// The action with this index (`None` unless `index < 8`).
    pub fn new(index: usize) -> Option<Action> {
        (index < ACTIONS).then_some(Action(index as u8))
    }

    /// Its index, `0..8` (also its sector and its network output).
    pub fn index(self) -> usize {
        self.0 as usize
    }

    /// The Eq. 6 unit move `(dx, dy)` in the map frame: components in {-1, 0, 1}, so the length
    /// is 1 for axis moves and √2 for diagonals.
    pub fn delta(self) -> (f64, f64) {
        DELTAS[self.index()]
    }

    /// Map-frame bearing of the move, radians CCW from east, `(-π, π]`: `(index - 1)·45°`.
    pub fn bearing(self) -> f64 {
        crate::frames::wrap_pi((self.0 as f64 - 1.0) * FRAC_PI_4)
    }

    /// The move in the opposite direction.
    pub fn opposite(self) -> Action {
        Action((self.0 + 4) % ACTIONS as u8)
    }

    /// The action whose bearing is closest to a map-frame bearing (ties go CCW).
    pub fn nearest(bearing_rad: f64) -> Action {
        Action(crate::perception::sector_of(bearing_rad) as u8)
    }
}

impl TryFrom<usize> for Action {
    type Error = usize;
    /// Fails with the index itself when it is not `< 8`.
    fn try_from(index: usize) -> Result<Self, usize> {
        Action::new(index).ok_or(index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deltas_match_eq6_and_bearings() {
        // THEN the table is Eq. 6 in order
        let want = [
            (1, -1),
            (1, 0),
            (1, 1),
            (0, 1),
            (-1, 1),
            (-1, 0),
            (-1, -1),
            (0, -1),
        ];
        for (a, (x, y)) in Action::ALL.iter().zip(want) {
            assert_eq!(a.delta(), (x as f64, y as f64));
            // AND the bearing is the delta's direction
            let (dx, dy) = a.delta();
            assert!(crate::frames::wrap_pi(dy.atan2(dx) - a.bearing()).abs() < 1e-12);
            // AND diagonals are √2 long
            let len = dx.hypot(dy);
            let want_len = if a.index() % 2 == 0 { 2f64.sqrt() } else { 1.0 };
            assert!((len - want_len).abs() < 1e-12);
        }
    }

    #[test]
    fn construction_and_helpers() {
        assert_eq!(Action::new(7).map(Action::index), Some(7));
        assert_eq!(Action::new(8), None);
        assert_eq!(Action::try_from(9), Err(9));
        assert_eq!(Action::ALL[1].opposite(), Action::ALL[5]);
        assert_eq!(Action::ALL[6].opposite(), Action::ALL[2]);
        for a in Action::ALL {
            assert_eq!(Action::nearest(a.bearing()), a);
            assert_eq!(Action::nearest(a.bearing() + 0.3), a);
        }
    }
}
