//! One decision per scan: levelled scan -> sectors -> noise filter -> policy -> position setpoint.
//!
//! [`Navigator::step`] is the only implementation of the paper's re-planner step. The flight
//! daemon, the SITL lockstep harness and the RL trainer's environment all call it, so what the
//! policy is trained on is what it flies with. It is pure: no I/O, no clock (time comes in with
//! the scan and the vehicle state).
//!
//! # Per step
//! 1. Level the scan with roll/pitch, drop ground hits, deskew by the yaw rate to the attitude's
//!    time ([`crate::perception::level`]).
//! 2. Lone close returns are dropped as speckle ([`crate::perception::drop_speckle`]), then
//!    Eq. 3 min-pooling into eight map-frame sectors ([`crate::perception::sectors`]).
//! 3. The paper's Algorithm 2 noise filter, then the `trust_raw_below_m` guard (below).
//! 4. The observation `[target - position, d_0..d_7]` goes to the [`Policy`].
//! 5. With the safety shield on (`shield_m > 0`), the policy ranks all eight moves
//!    ([`Policy::preferences`]); moves into sectors closer than `shield_m`, and moves along which
//!    a disc of `shield_corridor_m` would touch a return within `shield_m`, are excluded and the
//!    best remaining one is flown; if none remains, the setpoint holds position. In squeeze
//!    mode ([`Navigator::set_squeeze`], while the mission's route goes through a gap only the
//!    vehicle-radius grid opens) the disc shrinks to `squeeze_corridor_m` (and the threshold
//!    to `squeeze_shield_m` when that is set).
//! 6. The action becomes a position setpoint: `position + step_m · delta` horizontally, at the
//!    target's altitude, yaw held at the current yaw.
//!
//! # Choices *(ours)*
//! - **The drone does not turn.** Actions are map-frame moves and sectors are map-frame, so the
//!   heading does not matter to the decision; holding it avoids the extra deskew error and the
//!   lidar blur of yawing. The setpoint's yaw is the current yaw.
//! - **Altitude.** The paper has no vertical moves; the setpoint's `z` is the target's `z`, so a
//!   target at another height is approached by PX4's own altitude control.
//! - **Arrival.** Eq. 6 moves are grid steps, which cannot land on an arbitrary target. When the
//!   target is within `approach_m` (at least one step) horizontally and the line to it is clear
//!   beyond it (raw and filtered sector distance, and the shield's swept disc, all > distance +
//!   `arrive_margin_m`), the setpoint is the target itself. In a mission the target is the
//!   route's look-ahead point, so with the default 5 m this is also how the route is flown where
//!   nothing is near it: straight, at PX4's speed, the policy's moves taking over where
//!   something is. The policy is still asked (so stateful policies and the trainer see every step) and
//!   its action is reported in [`NavDecision::action`].
//! - **`trust_raw_below_m`.** Algorithm 2, as written, never reports a sudden persistent drop to
//!   1.5 m or less at its value (see [`crate::perception::filter`]). After the filter, any sector
//!   whose raw distance is below this threshold and below the filtered value takes the raw value.
//!   A one-scan spurious close return then costs one detour step, not a collision. `0` gives the
//!   paper's filter alone.
//! - **Rate.** The daemon calls `step` once per revolution (5-10 Hz), faster than the paper's
//!   one action per completed move. The setpoint then stays about one step ahead of the vehicle,
//!   so PX4's position controller flies at roughly `MPC_XY_P · step_m` (capped by its velocity
//!   limit), and a sector changes by much less than √2 between two decisions: the noise filter's
//!   bound still holds, with margin.
//! - **No target.** Until [`Navigator::set_target`], the target is the current position: the
//!   decision holds position and reports `reached`.

use crate::msg::{Scan, Setpoint, VehicleState};
use crate::perception::{
    LevelOptions, LevelSample, LevelStats, NoiseFilter, PerceptionError, SECTORS, ScanMotion,
    drop_speckle, level_into, min_pool, sector_of,
};
use crate::policy::{ACTIONS, Action, Observation, Policy};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Errors of the navigator.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NavigatorError {
    /// An option is outside its documented range.
    #[error("navigator option `{field}` = {value} is out of range: {why}")]
    OutOfRange {
        /// The option's name.
        field: &'static str,
        /// The offending value.
        value: f64,
        /// The allowed range, in words.
        why: &'static str,
    },
    /// A levelling option is out of range.
    #[error(transparent)]
    Perception(#[from] PerceptionError),
}

/// The re-planner's settings (`[navigator]` in the daemon's TOML).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavigatorOptions {
    /// Length of one axis move, metres, `> 0`; diagonal moves are `√2 ·` this (Eq. 6).
    /// Default 1.0 (the paper's unit moves).
    pub step_m: f64,
    /// Eq. 3's `det_range`: sector distances are capped here and the noise filter's
    /// `d_r = floor(det_range / 2)` derives from it, metres, `[2, 12]`. Default 5.0: five axis
    /// steps of warning, within the A1's reliable range on dark surfaces outdoors (its 12 m
    /// rating is for white targets), and `d_r = 2`, so a persistent drop triggers the filter's
    /// reset after two decisions.
    pub det_range_m: f64,
    /// Returns closer than this are the vehicle itself (arms, legs, props) and are ignored,
    /// metres, `[0, det_range_m)`. Default 0.15 (the A1's minimum range).
    pub min_range_m: f64,
    /// The target counts as reached within this horizontal distance, metres, `>= 0`.
    /// Default 1.0 (the paper's training used 3 m).
    pub reach_radius_m: f64,
    /// When the target is within one step, fly straight to it only if its sector is clear for at
    /// least this beyond it, metres, `>= 0`. Default 0.5.
    pub arrive_margin_m: f64,
    /// The final approach starts this far from the target (or one step, whichever is more),
    /// metres, `>= 0`: within it, once the line to the target is clear (sector, and the shield's
    /// swept disc when the corridor is on), the setpoint is the target itself. Default 5.0, the
    /// detection range: in a mission the target is the route's look-ahead point (3 m ahead), so
    /// the route is flown straight wherever nothing is near it and the policy's moves take over
    /// where something is (1000 farm episodes, D3QN + shield: 99.8% success against
    /// 99.0% at 2 m, mean time 83.5 s against 119.8 s). The trainer's environment keeps 2.0
    /// ([`crate::rl::env::TRAINED_APPROACH_M`]), so the policy also learns the open field.
    pub approach_m: f64,
    /// Apply the paper's Algorithm 2 noise filter. Default `true`.
    pub noise_filter: bool,
    /// After the filter, raw sector distances below this are trusted (see the module doc),
    /// metres, `>= 0`; 0 disables. Default 1.5 (the filter's own jump threshold).
    pub trust_raw_below_m: f64,
    /// Returns closer than this with no neighbouring return within `speckle_tolerance_m` are
    /// dropped as speckle before min-pooling ([`crate::perception::drop_speckle`]), metres,
    /// `>= 0`; 0 disables. Default 1.5.
    pub speckle_below_m: f64,
    /// Neighbour agreement for the speckle test, metres, `> 0`. Default 0.2.
    pub speckle_tolerance_m: f64,
    /// Safety shield: a move into a sector whose distance (the smaller of raw and filtered) is
    /// below this is excluded, and the policy's best remaining move is flown; when every move
    /// is excluded the vehicle holds position. Metres, `>= 0`; 0 turns the shield off.
    /// Default 1.0: one axis step, four times the airframe radius (the paper's Fig. 3 "choose
    /// or exclude an action based on the distance").
    pub shield_m: f64,
    /// The shield also sweeps a disc of this radius along each move through the levelled
    /// returns (not only the move's own 45° sector): a move is excluded when the disc would
    /// touch a return within `shield_m`. Metres, `>= 0`; 0 judges by the sector alone.
    /// Default 0.7: the airframe radius (0.25 m) plus 0.45 m, so a bar just outside the move's
    /// sector, or a fence the drone flies along, still counts, with room for the vehicle's
    /// momentum past a bar end and for how loosely real PX4 holds a setpoint: against PX4
    /// v1.16 (SIH) in real time, farm seeds 1-20 gave 20 of 20 at 0.7 m and 13 of 20 at
    /// 0.5 m, where the stand-in (which tracks its setpoints closely) flew 100 of 100 with
    /// either.
    pub shield_corridor_m: f64,
    /// The swept disc's radius while the mission squeezes through a gap that only the
    /// vehicle-radius re-plan grid opens ([`Navigator::set_squeeze`]), metres,
    /// `[0, shield_corridor_m]`. Default 0.35: the airframe radius (0.25 m) plus 0.1 m. A
    /// gap the full corridor cannot pass (under twice its radius) would otherwise hold the
    /// drone in front of it until the time limit, however often the route is planned through
    /// it.
    pub squeeze_corridor_m: f64,
    /// The shield's distance threshold (`shield_m`) in squeeze mode, metres,
    /// `[0, shield_m]`; 0 keeps `shield_m`. Default 0: 0.7 m gave the same 98.9% over 1000
    /// farm episodes (two timeouts fewer, two others more), so the larger margin stays.
    pub squeeze_shield_m: f64,
    /// The swept disc starts where the vehicle's current horizontal velocity carries it in
    /// this time, not where it is: a setpoint cannot stop a drone sliding past a bar end at
    /// once (PX4's position loop takes about a second to turn 0.8 m/s round), so a move is
    /// judged from where the vehicle will be. The final approach is judged the same way.
    /// Seconds, `[0, 3]`; 0 sweeps from the current position. Default 0.5.
    pub shield_lead_s: f64,
    /// Deskew bearings by the yaw rate over the revolution. Default `true`.
    pub deskew: bool,
    /// Drop returns that are the ground seen by a tilted scan plane. Default `true`.
    pub ground_reject: bool,
    /// Only beams pointing down by more than this can be ground hits, degrees, `[0, 90)`.
    /// Default 2.0.
    pub ground_min_depression_deg: f64,
    /// A downward beam ending within this height of the ground is a ground hit, metres, `>= 0`.
    /// Default 0.3.
    pub ground_tolerance_m: f64,
}

impl Default for NavigatorOptions {
    fn default() -> Self {
        let level = LevelOptions::default();
        NavigatorOptions {
            step_m: 1.0,
            det_range_m: 5.0,
            min_range_m: 0.15,
            reach_radius_m: 1.0,
            arrive_margin_m: 0.5,
            approach_m: 5.0,
            noise_filter: true,
            trust_raw_below_m: 1.5,
            speckle_below_m: 1.5,
            speckle_tolerance_m: 0.2,
            shield_m: 1.0,
            shield_corridor_m: 0.7,
            squeeze_corridor_m: 0.35,
            squeeze_shield_m: 0.0,
            shield_lead_s: 0.5,
            deskew: true,
            ground_reject: level.ground_reject,
            ground_min_depression_deg: level.ground_min_depression_deg,
            ground_tolerance_m: level.ground_tolerance_m,
        }
    }
}

impl NavigatorOptions {
    /// The levelling part.
    pub fn level_options(&self) -> LevelOptions {
        LevelOptions {
            ground_reject: self.ground_reject,
            ground_min_depression_deg: self.ground_min_depression_deg,
            ground_tolerance_m: self.ground_tolerance_m,
        }
    }

    /// Checks every field against its documented range; the first problem found.
    pub fn validate(&self) -> Result<(), NavigatorError> {
        match self.violations().into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Every field out of its documented range, each naming its key under `navigator`.
    pub fn problems(&self) -> Vec<String> {
        self.violations()
            .into_iter()
            .map(|e| match e {
                NavigatorError::OutOfRange { field, value, why }
                | NavigatorError::Perception(PerceptionError::OutOfRange { field, value, why }) => {
                    format!("navigator.{field} {why}, got {value}")
                }
            })
            .collect()
    }

    /// Every field out of its documented range, in field order.
    fn violations(&self) -> Vec<NavigatorError> {
        let mut out = Vec::new();
        let mut check = |field: &'static str, value: f64, ok: bool, why: &'static str| {
            if !(ok && value.is_finite()) {
                out.push(NavigatorError::OutOfRange { field, value, why });
            }
        };
        check("step_m", self.step_m, self.step_m > 0.0, "must be > 0");
        let det = self.det_range_m;
        check(
            "det_range_m",
            det,
            (2.0..=12.0).contains(&det),
            "must be in [2, 12]",
        );
        let min = self.min_range_m;
        check(
            "min_range_m",
            min,
            min >= 0.0 && min < det,
            "must be in [0, det_range_m)",
        );
        let r = self.reach_radius_m;
        check("reach_radius_m", r, r >= 0.0, "must be >= 0");
        let m = self.arrive_margin_m;
        check("arrive_margin_m", m, m >= 0.0, "must be >= 0");
        let ap = self.approach_m;
        check("approach_m", ap, ap >= 0.0, "must be >= 0");
        let t = self.trust_raw_below_m;
        check("trust_raw_below_m", t, t >= 0.0, "must be >= 0");
        let sp = self.speckle_below_m;
        check("speckle_below_m", sp, sp >= 0.0, "must be >= 0");
        let st = self.speckle_tolerance_m;
        check("speckle_tolerance_m", st, st > 0.0, "must be > 0");
        let sh = self.shield_m;
        check(
            "shield_m",
            sh,
            sh >= 0.0 && sh < det,
            "must be in [0, det_range_m)",
        );
        let sc = self.shield_corridor_m;
        check(
            "shield_corridor_m",
            sc,
            (0.0..=2.0).contains(&sc),
            "must be in [0, 2]",
        );
        let sq = self.squeeze_corridor_m;
        check(
            "squeeze_corridor_m",
            sq,
            (0.0..=sc).contains(&sq),
            "must be in [0, shield_corridor_m]",
        );
        let ss = self.squeeze_shield_m;
        check(
            "squeeze_shield_m",
            ss,
            (0.0..=sh).contains(&ss),
            "must be in [0, shield_m]",
        );
        let sl = self.shield_lead_s;
        check(
            "shield_lead_s",
            sl,
            (0.0..=3.0).contains(&sl),
            "must be in [0, 3]",
        );
        out.extend(
            self.level_options()
                .violations()
                .into_iter()
                .map(NavigatorError::Perception),
        );
        out
    }
}

/// Everything one step decided, for the caller and for logs.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct NavDecision {
    /// What the policy saw: direction to the target and the sectors after the filter (and the
    /// `trust_raw_below_m` guard).
    pub observation: Observation,
    /// The sectors straight from min-pooling, before the filter.
    pub raw_sectors: [f32; SECTORS],
    /// The action flown: the policy's, or the shield's replacement; when the shield holds, the
    /// policy's first choice (not flown).
    pub action: Action,
    /// The policy's own first choice, before the shield.
    pub chosen: Action,
    /// The policy's Q-values behind `chosen`, when it has them ([`Policy::has_q_values`]) and
    /// the shield asked for them.
    pub q_values: Option<[f32; ACTIONS]>,
    /// What the safety shield did.
    pub shield: ShieldVerdict,
    /// The position setpoint to send (always [`Setpoint::Position`]).
    pub setpoint: Setpoint,
    /// Horizontal distance from the vehicle to the target, metres.
    pub distance_to_target: f64,
    /// Within `reach_radius_m` of the target.
    pub reached: bool,
    /// The setpoint is the target itself (arrival), not a step along the action.
    pub final_approach: bool,
    /// What levelling kept and dropped.
    pub level_stats: LevelStats,
}

/// What the safety shield did to the policy's choice.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ShieldVerdict {
    /// The shield is off (`shield_m = 0`), or the step was the final approach.
    Off,
    /// The policy's first choice was allowed.
    Passed,
    /// The first choice was excluded; the best allowed action was flown instead.
    Replaced,
    /// Every move was excluded: the setpoint holds the current position.
    Held,
}

/// The perceived part of a step: what the policy is asked about.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Percept {
    /// Direction to the target and the filtered sectors.
    pub observation: Observation,
    /// The sectors straight from min-pooling, before the filter.
    pub raw_sectors: [f32; SECTORS],
    /// The Algorithm 2 filter's output, before the `trust_raw_below_m` guard (the paper's own
    /// state; equal to `raw_sectors` when the filter is off).
    pub filtered_sectors: [f32; SECTORS],
    /// What levelling kept and dropped.
    pub level_stats: LevelStats,
    /// Per action: how far a disc of `shield_corridor_m` can move along it before touching a
    /// levelled return, metres, capped at `det_range_m` ([`corridor_clearance`]); `det_range_m`
    /// everywhere when the corridor check is off.
    pub corridor_m: [f32; ACTIONS],
}

impl Percept {
    /// The distance the shield judges move `i` by: the smallest of raw and filtered sector
    /// distance (the filter may hold back a real sudden obstacle for a step or two) and the
    /// move's swept-disc clearance.
    pub fn guarded_distance(&self, i: usize) -> f32 {
        self.raw_sectors[i]
            .min(self.observation.sectors[i])
            .min(self.corridor_m[i])
    }
}

/// Per action, how far a disc of radius `half_width_m` centred on the vehicle can travel along
/// the move (map-frame bearing [`Action::bearing`]) before it touches one of `returns` (heading-
/// frame bearings, vehicle at `yaw`), capped at `cap_m`. The disc starts at `lead_m` from the
/// vehicle (map-frame east/north offset: where its velocity carries it, see
/// [`NavigatorOptions::shield_lead_s`]; zero for its current position). Returns closer than
/// `min_range_m` to the vehicle are the airframe and ignored; returns behind the disc's start
/// (relative to the move) never block it, so a move away from an obstacle is always allowed.
pub fn corridor_clearance(
    returns: &[LevelSample],
    yaw: f64,
    lead_m: [f64; 2],
    half_width_m: f32,
    min_range_m: f32,
    cap_m: f32,
) -> [f32; ACTIONS] {
    let bearings: [f64; ACTIONS] = std::array::from_fn(|a| Action::ALL[a].bearing());
    sweep(
        returns,
        yaw,
        lead_m,
        bearings,
        half_width_m,
        min_range_m,
        cap_m,
    )
}

/// [`corridor_clearance`] for `N` arbitrary map-frame bearings (radians CCW from east).
fn sweep<const N: usize>(
    returns: &[LevelSample],
    yaw: f64,
    lead_m: [f64; 2],
    bearings: [f64; N],
    half_width_m: f32,
    min_range_m: f32,
    cap_m: f32,
) -> [f32; N] {
    let mut out = [cap_m; N];
    if half_width_m <= 0.0 {
        return out;
    }
    // Each direction in the heading frame.
    let rel: [f32; N] = std::array::from_fn(|a| (bearings[a] - yaw) as f32);
    let (cs, sn): ([f32; N], [f32; N]) = (rel.map(f32::cos), rel.map(f32::sin));
    // The disc's start in the heading frame.
    let (cy, sy) = (yaw.cos(), yaw.sin());
    let (ox, oy) = (
        (cy * lead_m[0] + sy * lead_m[1]) as f32,
        (-sy * lead_m[0] + cy * lead_m[1]) as f32,
    );
    let hw2 = half_width_m * half_width_m;
    let reach = cap_m + half_width_m + ox.hypot(oy);
    for s in returns {
        let r = s.range_m;
        if r < min_range_m || r > reach {
            continue;
        }
        let (px, py) = (r * s.bearing_rad.cos() - ox, r * s.bearing_rad.sin() - oy);
        // Without branches, so that the directions go through in SIMD lanes; a direction the
        // return does not block computes its value and keeps the old one.
        for a in 0..N {
            let along = px * cs[a] + py * sn[a];
            let lat = py * cs[a] - px * sn[a];
            let gap = hw2 - lat * lat;
            // The disc's centre touches the return this far along the move.
            let free = (along - gap.max(0.0).sqrt()).max(0.0);
            let blocks = (along > 0.0) & (gap > 0.0) & (free < out[a]);
            out[a] = if blocks { free } else { out[a] };
        }
    }
    out
}

/// The shield's choice from the policy's preferences: the highest-scoring action whose
/// [`Percept::guarded_distance`] is at least `shield_m` (ties: the lower index), or `None` when every move is excluded.
/// Returns the policy's own first choice as the second value.
pub fn shield_choice(
    prefs: &[f32; ACTIONS],
    percept: &Percept,
    shield_m: f32,
) -> (Option<Action>, Action) {
    let mut order: [usize; ACTIONS] = std::array::from_fn(|i| i);
    // Stable sort, NaN scores last: ties keep the lower index.
    order.sort_by(|&a, &b| {
        let (x, y) = (prefs[a], prefs[b]);
        y.partial_cmp(&x)
            .unwrap_or_else(|| x.is_nan().cmp(&y.is_nan()))
    });
    let first = Action::ALL[order[0]];
    let allowed = order
        .into_iter()
        .find(|&i| percept.guarded_distance(i) >= shield_m)
        .map(|i| Action::ALL[i]);
    (allowed, first)
}

/// The per-scan decision chain with its state (the noise filter, the target, the policy).
pub struct Navigator {
    opts: NavigatorOptions,
    level_opts: LevelOptions,
    policy: Box<dyn Policy>,
    filter: NoiseFilter,
    target: Option<Vector3<f64>>,
    levelled: Vec<LevelSample>,
    squeeze: bool,
}

impl std::fmt::Debug for Navigator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Navigator")
            .field("opts", &self.opts)
            .field("policy", &self.policy.name())
            .field("filter", &self.filter)
            .field("target", &self.target)
            .finish()
    }
}

impl Navigator {
    /// A navigator with these options and this policy; fails if an option is out of range.
    pub fn new(opts: NavigatorOptions, policy: Box<dyn Policy>) -> Result<Self, NavigatorError> {
        opts.validate()?;
        Ok(Navigator {
            level_opts: opts.level_options(),
            filter: NoiseFilter::new(opts.det_range_m as f32),
            opts,
            policy,
            target: None,
            levelled: Vec::with_capacity(1024),
            squeeze: false,
        })
    }

    /// Sets the target (map frame ENU, metres). The filter keeps its history: the scene did not
    /// change because the goal did.
    pub fn set_target(&mut self, target: Vector3<f64>) {
        self.target = Some(target);
    }

    /// Squeeze mode: the shield's swept disc shrinks to
    /// [`NavigatorOptions::squeeze_corridor_m`] (the mission sets it while its route goes
    /// through a gap planned at the vehicle radius alone).
    pub fn set_squeeze(&mut self, on: bool) {
        self.squeeze = on;
    }

    /// Whether squeeze mode is on ([`Navigator::set_squeeze`]).
    pub fn squeeze(&self) -> bool {
        self.squeeze
    }

    /// The swept disc's radius now, metres.
    fn corridor_radius_m(&self) -> f32 {
        if self.squeeze {
            self.opts.squeeze_corridor_m as f32
        } else {
            self.opts.shield_corridor_m as f32
        }
    }

    /// The current target (`None` before [`Navigator::set_target`]).
    pub fn target(&self) -> Option<Vector3<f64>> {
        self.target
    }

    /// Forgets the filter's history and the policy's state (new episode or flight, or after a
    /// gap in the scans). The target is kept.
    pub fn reset(&mut self) {
        self.filter.reset();
        self.policy.reset();
    }

    /// The options in use.
    pub fn options(&self) -> &NavigatorOptions {
        &self.opts
    }

    /// The policy's name.
    pub fn policy_name(&self) -> &str {
        self.policy.name()
    }

    /// One decision for one revolution and the vehicle state that goes with it:
    /// [`Navigator::perceive`], the policy (through the shield when `shield_m > 0`), then
    /// [`Navigator::command`].
    pub fn step(&mut self, scan: &Scan, state: &VehicleState) -> NavDecision {
        let percept = self.perceive(scan, state);
        let shield_m = if self.squeeze && self.opts.squeeze_shield_m > 0.0 {
            self.opts.squeeze_shield_m as f32
        } else {
            self.opts.shield_m as f32
        };
        let mut q_values = None;
        let (action, verdict, chosen) = if shield_m > 0.0 {
            let prefs = self.policy.preferences(&percept.observation);
            if self.policy.has_q_values() {
                q_values = Some(prefs);
            }
            match shield_choice(&prefs, &percept, shield_m) {
                (Some(a), first) if a == first => (a, ShieldVerdict::Passed, first),
                (Some(a), first) => (a, ShieldVerdict::Replaced, first),
                (None, first) => (first, ShieldVerdict::Held, first),
            }
        } else {
            let a = self.policy.act(&percept.observation);
            (a, ShieldVerdict::Off, a)
        };
        NavDecision {
            chosen,
            q_values,
            ..self.command(&percept, action, verdict, state)
        }
    }

    /// Steps 1-4 of the chain: levelling, min-pooling, the filter and the observation. The RL
    /// environment calls this and [`Navigator::command`] around the trainer's own action choice.
    pub fn perceive(&mut self, scan: &Scan, state: &VehicleState) -> Percept {
        let o = &self.opts;
        let mut motion = ScanMotion::from_state(scan, state);
        if !o.deskew {
            motion.yaw_rate = 0.0;
        }
        let level_stats = level_into(&scan.samples, &motion, &self.level_opts, &mut self.levelled);
        drop_speckle(
            &mut self.levelled,
            o.speckle_below_m as f32,
            o.speckle_tolerance_m as f32,
        );
        let det = o.det_range_m as f32;
        let raw = min_pool(&self.levelled, state.yaw, det, o.min_range_m as f32);
        let corridor_m = corridor_clearance(
            &self.levelled,
            state.yaw,
            self.lead_m(state),
            self.corridor_radius_m(),
            o.min_range_m as f32,
            det,
        );
        let filtered = if o.noise_filter {
            self.filter.apply(raw)
        } else {
            raw
        };
        let mut sectors = filtered;
        let trust = o.trust_raw_below_m as f32;
        for (s, &r) in sectors.iter_mut().zip(&raw) {
            if r < trust && r < *s {
                *s = r;
            }
        }
        let pos = state.position;
        let target = self.target.unwrap_or(pos);
        let dir = target - pos;
        Percept {
            observation: Observation {
                direction: [dir.x as f32, dir.y as f32, dir.z as f32],
                sectors,
            },
            raw_sectors: raw,
            filtered_sectors: filtered,
            level_stats,
            corridor_m,
        }
    }

    /// Where the vehicle's horizontal velocity carries it in `shield_lead_s` (map frame
    /// east/north offset, metres): the start of the shield's swept disc.
    fn lead_m(&self, state: &VehicleState) -> [f64; 2] {
        let t = self.opts.shield_lead_s;
        [state.velocity.x * t, state.velocity.y * t]
    }

    /// The returns of the latest scan after levelling and the speckle test (heading-frame
    /// bearings, horizontal ranges): what the mission's obstacle memory records.
    pub fn returns(&self) -> &[LevelSample] {
        &self.levelled
    }

    /// Step 5: the action becomes a position setpoint (or the target itself on the final
    /// approach, or a hold when the shield excluded every move).
    pub fn command(
        &self,
        percept: &Percept,
        action: Action,
        verdict: ShieldVerdict,
        state: &VehicleState,
    ) -> NavDecision {
        let o = &self.opts;
        let pos = state.position;
        let target = self.target.unwrap_or(pos);
        let dir = target - pos;
        let raw = &percept.raw_sectors;
        let sectors = &percept.observation.sectors;
        let distance_to_target = dir.x.hypot(dir.y);
        let reached = distance_to_target <= o.reach_radius_m;
        let ts = sector_of(dir.y.atan2(dir.x));
        let direct_free = f64::from(raw[ts].min(sectors[ts]));
        // Within a millimetre there is no line to check: hold (this is also the no-target case).
        let needed = distance_to_target + o.arrive_margin_m;
        let final_approach = distance_to_target <= o.step_m.max(o.approach_m)
            && (distance_to_target < 1e-3
                || (direct_free > needed && {
                    let [swept] = sweep(
                        &self.levelled,
                        state.yaw,
                        self.lead_m(state),
                        [dir.y.atan2(dir.x)],
                        self.corridor_radius_m(),
                        o.min_range_m as f32,
                        o.det_range_m as f32,
                    );
                    f64::from(swept) > needed
                }));
        let (position, shield) = if final_approach {
            (target, ShieldVerdict::Off)
        } else if verdict == ShieldVerdict::Held {
            (Vector3::new(pos.x, pos.y, target.z), verdict)
        } else {
            let (dx, dy) = action.delta();
            (
                Vector3::new(pos.x + o.step_m * dx, pos.y + o.step_m * dy, target.z),
                verdict,
            )
        };
        NavDecision {
            observation: percept.observation,
            raw_sectors: *raw,
            action,
            chosen: action,
            q_values: None,
            shield,
            setpoint: Setpoint::Position {
                position,
                yaw: state.yaw,
            },
            distance_to_target,
            reached,
            final_approach,
            level_stats: percept.level_stats,
        }
    }
}

#[cfg(test)]
mod tests;
