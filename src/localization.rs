//! Localization mode: the drone's pose in the saved survey map from each scan, sent to PX4 as
//! ODOMETRY (external vision) at a fixed rate. Pure: the daemon loads the map; this decides
//! what to send and when.
//!
//! Between scans (5.5 per second on the A1) the last matched pose is propagated with the
//! autopilot's own motion since that scan (`localizer::propagate`), so PX4 gets a smooth stream
//! at `rate_hz`. Each scan's match is checked (score, fit, covariance, jump, see
//! [`crate::mapping::localizer`]); a status change is reported as a STATUSTEXT, and
//! [`LiveLocalizer::status`] is the hook a failsafe can read.

use crate::autopilot::OdometryInput;
use crate::mapping::localizer::{
    LocStatus, Localization, Localizer, LocalizerError, LocalizerOptions, propagate, relative,
};
use crate::mapping::map_file::MapImage;
use crate::msg::{Pose2, Scan, VehicleState};
use crate::perception::LevelOptions;
use crate::perception::level::{MatchInput, scan_middle};
use crate::time::Timestamp;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// The `[localization]` section of the daemon config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizationConfig {
    /// Localize in the survey map (`planning.map`) and send ODOMETRY to PX4.
    pub enabled: bool,
    /// ODOMETRY rate, Hz (PX4 wants 30-50).
    pub rate_hz: f64,
    /// When the poses go to PX4 as ODOMETRY: only while PX4 fuses them (the default), or
    /// always.
    pub odometry: OdometrySend,
    /// Land when the localization diverges in flight (the position source is gone), and do
    /// not take off while it is diverged.
    pub land_on_divergence: bool,
    /// Deskew each scan for the vehicle's translation during the revolution (the autopilot's
    /// velocity), as the mapper does (`mapping.deskew_translation`). On by default: without it
    /// a 2 m/s flight smears each scan over 0.36 m and the match degrades until it diverges.
    pub deskew_translation: bool,
    /// Where the first pose comes from: `"takeoff"` (the autopilot's position through
    /// `planning.map_origin_in_local_m`, searched within `localizer.init_search_radius_m`)
    /// or `"search"` (a search of the whole map on the first scan, for a vehicle started
    /// anywhere in it; about 0.1-0.3 s, on the ground).
    pub start: StartPose,
    /// The localizer (matching, divergence rules, global search).
    pub localizer: LocalizerOptions,
}

/// When localization mode sends its poses to PX4 (`[localization] odometry`).
///
/// ODOMETRY carries no target, so PX4 forwards it to every link with forwarding on: with
/// `MAV_1_FORWARD = 1` (relax's STATUSTEXT to the ground station) 30 Hz of it, about 7 kB/s,
/// goes to the telemetry radio too. It is worth that only when EKF2 uses it.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OdometrySend {
    /// While PX4 fuses external vision: EKF2_EV_CTRL has a bit of 0-3 set (horizontal or
    /// vertical position, velocity, yaw). It is read as soon as PX4 is heard, passenger or not;
    /// the poses are held until PX4 answers (on the ground, before anything flies), and sent
    /// when it cannot be known (no answer, or `[autopilot.params] enabled = false`).
    Fused,
    /// Every pose, also when EKF2 ignores it (for instance to log relax's pose in PX4's ULog
    /// beside the GPS's, as `vehicle_visual_odometry`).
    Always,
}

/// Where localization mode takes its first pose from (`[localization] start`).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartPose {
    /// The takeoff point: the autopilot's pose in the map, give or take the start search.
    Takeoff,
    /// A search over the whole map ([`crate::mapping::localizer::Localizer::global_search`]).
    Search,
}

impl Default for LocalizationConfig {
    fn default() -> Self {
        LocalizationConfig {
            enabled: false,
            rate_hz: 30.0,
            odometry: OdometrySend::Fused,
            land_on_divergence: true,
            deskew_translation: true,
            start: StartPose::Takeoff,
            localizer: LocalizerOptions::default(),
        }
    }
}

impl LocalizationConfig {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if !(1.0..=100.0).contains(&self.rate_hz) {
            p.push(format!(
                "localization.rate_hz must be within 1..=100 Hz, got {}",
                self.rate_hz
            ));
        }
        p.extend(self.localizer.problems("localization.localizer"));
        p
    }
}

/// The autopilot's pose (map frame) and horizontal velocity (ENU, m/s) at an instant: where
/// its motion since is measured from.
#[derive(Copy, Clone, Debug, PartialEq)]
struct Anchor {
    pose: Pose2,
    velocity: [f64; 2],
    at: Timestamp,
}

/// A change of the autopilot's position that its velocity misses by more than this, metres,
/// is an estimator reset, not motion: EKF2 moving its position onto relax's own ODOMETRY (a
/// start away from the configured takeoff point), or onto GPS after a glitch. Over one
/// revolution (0.18 s) a velocity error of 0.2 m/s misses by under 4 cm.
pub const RESET_JUMP_M: f64 = 0.25;

/// The autopilot's motion from `from` to `to`, as a body-frame delta at `from` (see
/// [`relative`]). Where its position jumped beyond what its velocity explains
/// ([`RESET_JUMP_M`]), the displacement is its velocity's, averaged over the interval: a
/// reset fed into the prediction would be matched as motion, and fed into the ODOMETRY sent
/// between scans it would move PX4 again by what it just moved.
fn autopilot_motion(from: &Anchor, to: &Anchor) -> Pose2 {
    let dt = to.at.secs_since(from.at);
    let by_velocity = [
        0.5 * (from.velocity[0] + to.velocity[0]) * dt,
        0.5 * (from.velocity[1] + to.velocity[1]) * dt,
    ];
    let (dx, dy) = (to.pose.x - from.pose.x, to.pose.y - from.pose.y);
    let target = if (dx - by_velocity[0]).hypot(dy - by_velocity[1]) > RESET_JUMP_M {
        Pose2 {
            x: from.pose.x + by_velocity[0],
            y: from.pose.y + by_velocity[1],
            yaw: to.pose.yaw,
        }
    } else {
        to.pose
    };
    relative(from.pose, target)
}

/// The localizer in flight. See the module doc.
pub struct LiveLocalizer {
    loc: Localizer,
    cfg: LocalizationConfig,
    map_origin_in_local: [f64; 2],
    level: LevelOptions,
    input: MatchInput,
    /// The last match and the autopilot's pose (map frame) at that scan's middle.
    last: Option<(Localization, Anchor)>,
    next_send: Timestamp,
    status: Option<LocStatus>,
    trajectory: Vec<(Timestamp, Pose2)>,
    /// [`LiveLocalizer::restart`]: start again at the next scan from the autopilot's pose,
    /// its heading turned by this, radians.
    restart: Option<f64>,
}

impl LiveLocalizer {
    /// A localizer in `map`, whose origin is at `map_origin_in_local` in PX4's local frame.
    pub fn new(
        map: &MapImage,
        cfg: LocalizationConfig,
        map_origin_in_local: [f64; 2],
    ) -> Result<Self, LocalizerError> {
        Ok(LiveLocalizer {
            loc: Localizer::from_map(map, cfg.localizer)?,
            cfg,
            map_origin_in_local,
            level: LevelOptions::default(),
            input: MatchInput::default(),
            last: None,
            next_send: Timestamp::ZERO,
            status: None,
            trajectory: Vec::new(),
            restart: None,
        })
    }

    /// The autopilot's pose now, as an anchor.
    fn autopilot_now(&self, v: &VehicleState) -> Anchor {
        Anchor {
            pose: self.local_to_map(Pose2 {
                x: v.position.x,
                y: v.position.y,
                yaw: v.yaw,
            }),
            velocity: [v.velocity.x, v.velocity.y],
            at: v.position_at.unwrap_or(v.stamp),
        }
    }

    fn local_to_map(&self, p: Pose2) -> Pose2 {
        Pose2 {
            x: p.x - self.map_origin_in_local[0],
            y: p.y - self.map_origin_in_local[1],
            yaw: p.yaw,
        }
    }

    /// Matches one scan. The first one starts at the autopilot's pose (the takeoff point).
    /// Returns the match and, when the status changed, a line for the ground station.
    pub fn on_scan(&mut self, scan: &Scan, v: &VehicleState) -> (Localization, Option<String>) {
        // The pose the points are seen from: the autopilot's at the revolution's middle.
        let mid = self
            .input
            .prepare(scan, v, &self.level, self.cfg.deskew_translation);
        let ap = Anchor {
            pose: self.local_to_map(mid),
            velocity: [v.velocity.x, v.velocity.y],
            at: scan_middle(scan),
        };
        let mut found = None;
        if let Some(turn) = self.restart.take() {
            self.last = None;
            self.loc.set_pose(Pose2 {
                yaw: crate::frames::wrap_pi(ap.pose.yaw + turn),
                ..ap.pose
            });
        }
        if self.last.is_none() && self.loc.pose().is_none() {
            match self.cfg.start {
                StartPose::Takeoff => self.loc.set_pose(ap.pose),
                // Not found: the pose stays unset, and the update below reports Diverged.
                StartPose::Search => found = Some(self.loc.global_search(self.input.points())),
            }
        }
        let hint = self
            .last
            .as_ref()
            .map(|(l, ap_then)| propagate(l.pose, autopilot_motion(ap_then, &ap)));
        let l = self.loc.update(scan.stamp, self.input.points(), hint);
        tracing::debug!(
            samples = scan.samples.len(),
            points = self.input.points().len(),
            ap_x = ap.pose.x,
            ap_y = ap.pose.y,
            ap_yaw_deg = ap.pose.yaw.to_degrees(),
            x = l.pose.x,
            y = l.pose.y,
            yaw_deg = l.pose.yaw.to_degrees(),
            fit = l.inlier_fraction,
            score = l.score,
            jump_m = l.jump_m,
            status = ?l.status,
            "localizer match"
        );
        let changed = self.status != Some(l.status);
        self.status = Some(l.status);
        self.trajectory.push((scan.stamp, l.pose));
        self.last = Some((l, ap));
        let status =
            changed.then(|| format!("relax: localization {:?} (quality {})", l.status, l.quality));
        // The search's line carries the status change, if any, after it.
        let then = || {
            status.as_deref().map_or(String::new(), |s| {
                format!("; {}", s.trim_start_matches("relax: "))
            })
        };
        let note = match found {
            Some(Some((p, fit))) => Some(format!(
                "relax: localization start found by a map search at ({:.2}, {:.2}) m, {:.0} deg, fit {fit:.2}{}",
                p.x,
                p.y,
                p.yaw.to_degrees(),
                then()
            )),
            Some(None) => Some(format!(
                "relax: localization start not found by a map search{}",
                then()
            )),
            None => status,
        };
        (l, note)
    }

    /// The ODOMETRY to send now, if one is due: the last match moved by the autopilot's motion
    /// since that scan, in PX4's local frame.
    pub fn poll_odometry(&mut self, now: Timestamp, v: &VehicleState) -> Option<OdometryInput> {
        if now < self.next_send {
            return None;
        }
        let (l, ap_then) = self.last.as_ref()?;
        // Scheduled from the last due time, not from `now`: the caller's timer is coarser than
        // the period, and restarting from `now` would lose the remainder every time (30 Hz
        // came out as about 19 Hz in the SITL).
        let period = Duration::from_secs_f64(1.0 / self.cfg.rate_hz);
        self.next_send = if now >= self.next_send + period {
            now + period
        } else {
            self.next_send + period
        };
        let p = propagate(l.pose, autopilot_motion(ap_then, &self.autopilot_now(v)));
        let o = self.map_origin_in_local;
        Some(OdometryInput {
            // The pose is the vehicle's as of the autopilot's newest position.
            stamp: v.position_at.map_or(now, |t| t.min(now)),
            position: Vector3::new(p.x + o[0], p.y + o[1], v.position.z),
            roll: v.roll,
            pitch: v.pitch,
            yaw: p.yaw,
            var_xy_m2: (l.covariance[0][0].max(l.covariance[1][1])) as f32,
            var_z_m2: f32::NAN,
            var_yaw_rad2: l.covariance[2][2] as f32,
            reset_counter: l.reset_counter,
            quality: if l.status == LocStatus::Diverged {
                -1
            } else {
                l.quality.min(100) as i8
            },
            local_frd: false,
        })
    }

    /// When the next ODOMETRY falls due; None before the first match (a scan comes first).
    pub fn next_odometry_due(&self) -> Option<Timestamp> {
        self.last.as_ref().map(|_| self.next_send)
    }

    /// Whether a divergence should land the vehicle.
    pub fn land_on_divergence(&self) -> bool {
        self.cfg.land_on_divergence
    }

    /// The latest status: the hook for failsafes (None before the first scan).
    pub fn status(&self) -> Option<LocStatus> {
        self.status
    }

    /// Starts again at the next scan from the autopilot's pose, its heading turned by
    /// `yaw_offset` radians (the start search then looks about it), as at takeoff.
    pub fn restart(&mut self, yaw_offset: f64) {
        self.restart = Some(yaw_offset);
    }

    /// The autopilot's heading at the last scan's middle (map frame = PX4's local frame
    /// turned by nothing), radians; None before the first scan.
    pub fn autopilot_yaw_at_last_scan(&self) -> Option<f64> {
        self.last.as_ref().map(|(_, a)| a.pose.yaw)
    }

    /// Matched poses per scan, in the map frame.
    pub fn trajectory(&self) -> &[(Timestamp, Pose2)] {
        &self.trajectory
    }
}

/// PX4's height (above its local origin, the takeoff point) below which a landing in Land
/// holds the pose ([`LandingHold`]) even while the match tracks: the landing's last metre, where
/// the scan plane meets the floor. At the touchdown in the real PX4 SITL the matches slid
/// 0.7 m while still tracking.
pub const LANDING_HOLD_BELOW_M: f64 = 1.0;

/// The landing's hold on the poses PX4 fuses.
///
/// In the landing's last metre and on the ground the scan plane tilts into the floor (the real
/// PX4 SITL touched down at 2-5 degrees): the levelled scan keeps a few returns or none, and
/// the match slides or is lost. Without a fused position EKF2 dead-reckons, and on the ground
/// its velocity ran away to 1.4 m/s within seconds. PX4's controller then tilted the landed
/// vehicle by up to 20 degrees against that drift and its land detector waited 9 s. A vehicle
/// in PX4's Land mode descends on the spot and a landed one does not move, so once in Land the
/// match no longer counts (below [`LANDING_HOLD_BELOW_M`], or a scan that does not track), the
/// pose last sent goes on being sent, unchanged but for its time and attitude, until the
/// vehicle leaves Land (it disarmed, or a pilot took it).
#[derive(Clone, Debug, Default)]
pub struct LandingHold {
    last_sent: Option<OdometryInput>,
    held: Option<OdometryInput>,
}

impl LandingHold {
    /// The ODOMETRY to send in place of `odo`. `in_land`: the mission is landing and PX4 is in
    /// Land (or still in Offboard, relax's Land request on its way); `matching`: the
    /// localizer's latest scan tracked, above the landing's last metre. Returns the held pose
    /// when the hold began with this call.
    pub fn apply(
        &mut self,
        odo: OdometryInput,
        in_land: bool,
        matching: bool,
    ) -> (OdometryInput, Option<OdometryInput>) {
        if !in_land {
            self.held = None;
        } else if self.held.is_none() && !matching {
            // Only a pose PX4 fused is worth holding (quality -1 and 0 are not fused).
            self.held = self.last_sent.filter(|o| o.quality > 0);
            if let Some(h) = self.held {
                return (Self::hold(h, &odo), Some(h));
            }
        }
        match self.held {
            Some(h) => (Self::hold(h, &odo), None),
            None => {
                self.last_sent = Some(odo);
                (odo, None)
            }
        }
    }

    /// `held` as of `now`'s time, attitude and height (those are PX4's own).
    fn hold(held: OdometryInput, now: &OdometryInput) -> OdometryInput {
        OdometryInput {
            stamp: now.stamp,
            roll: now.roll,
            pitch: now.pitch,
            position: Vector3::new(held.position.x, held.position.y, now.position.z),
            ..held
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn anchor(x: f64, y: f64, vx: f64, vy: f64, t_s: f64) -> Anchor {
        Anchor {
            pose: Pose2 { x, y, yaw: 0.5 },
            velocity: [vx, vy],
            at: Timestamp::from_secs_f64(t_s),
        }
    }

    fn odometry(x: f64, t_s: f64, quality: i8) -> OdometryInput {
        OdometryInput {
            stamp: Timestamp::from_secs_f64(t_s),
            position: Vector3::new(x, 2.0, 0.5),
            roll: 0.01,
            pitch: 0.02,
            yaw: 0.3,
            var_xy_m2: 0.004,
            // Finite, so that poses compare equal (relax sends NaN).
            var_z_m2: 1.0,
            var_yaw_rad2: 0.001,
            reset_counter: 3,
            quality,
            local_frd: false,
        }
    }

    #[test]
    fn the_landing_holds_the_last_fused_pose_once_the_match_is_lost_and_only_in_land() {
        let mut hold = LandingHold::default();
        // Cruising, and landing while the match tracks: the poses go out as they are.
        let (o, began) = hold.apply(odometry(1.0, 1.0, 90), false, false);
        assert_eq!((o, began), (odometry(1.0, 1.0, 90), None));
        let (o, began) = hold.apply(odometry(1.1, 1.1, 80), true, true);
        assert_eq!((o, began), (odometry(1.1, 1.1, 80), None));
        // The match is lost in Land: the last pose sent is held from then on, at the new
        // time, attitude and height; the slide in x and the failed quality do not go out.
        let mut lost = odometry(1.6, 1.2, -1);
        lost.roll = 0.07;
        lost.position.z = 0.1;
        let (o, began) = hold.apply(lost, true, false);
        assert_eq!(began, Some(odometry(1.1, 1.1, 80)));
        assert!(hold.held.is_some());
        assert_eq!(
            (o.position, o.stamp, o.roll, o.quality, o.reset_counter),
            (Vector3::new(1.1, 2.0, 0.1), lost.stamp, 0.07, 80, 3)
        );
        // A match that tracks again does not end the hold (on the ground it slides).
        let (o, began) = hold.apply(odometry(2.0, 1.3, 95), true, true);
        assert_eq!(
            (o.position.x, o.stamp, began),
            (1.1, Timestamp::from_secs_f64(1.3), None)
        );
        // Out of Land (disarmed, or a pilot's mode): the poses go out as they are again.
        let (o, _) = hold.apply(odometry(2.1, 1.4, 95), false, true);
        assert_eq!(o, odometry(2.1, 1.4, 95));
        assert!(hold.held.is_none());
    }

    #[test]
    fn the_landing_holds_nothing_px4_did_not_fuse() {
        // GIVEN the match already lost before the landing (a divergence landing): the last
        // pose sent carried quality 0
        let mut hold = LandingHold::default();
        hold.apply(odometry(1.0, 1.0, 0), false, false);
        // THEN nothing is held: PX4's own failsafe and estimate keep the vehicle
        let (o, began) = hold.apply(odometry(1.5, 1.1, -1), true, false);
        assert_eq!(
            (o, began, hold.held.is_some()),
            (odometry(1.5, 1.1, -1), None, false)
        );
    }

    #[test]
    fn autopilot_motion_follows_the_position_but_not_a_reset() {
        // 2 m/s east for 0.2 s, the position agreeing: the position's own displacement counts
        // (it carries the acceleration the two velocities only average).
        let from = anchor(1.0, 2.0, 2.0, 0.0, 10.0);
        let moved = anchor(1.43, 2.02, 2.2, 0.0, 10.2);
        let d = autopilot_motion(&from, &moved);
        assert_eq!(d, relative(from.pose, moved.pose));
        // The same interval, but the estimator moved its position 0.7 m (a reset onto our own
        // ODOMETRY): the motion is the velocity's, 0.42 m east, and the reset is not in it.
        let reset = anchor(1.43 - 0.6, 2.02 + 0.4, 2.2, 0.0, 10.2);
        let d = autopilot_motion(&from, &reset);
        let expect = relative(
            from.pose,
            Pose2 {
                x: 1.0 + 0.42,
                y: 2.0,
                yaw: 0.5,
            },
        );
        assert!(
            (d.x - expect.x).abs() < 1e-9 && (d.y - expect.y).abs() < 1e-9,
            "{d:?}"
        );
        // Just inside the tolerance, it is motion.
        let near = anchor(1.43 + 0.2, 2.02, 2.2, 0.0, 10.2);
        assert_eq!(
            autopilot_motion(&from, &near),
            relative(from.pose, near.pose)
        );
    }
}
