//! The heading aid: PX4's heading checked against the survey map while GPS flies the mission.
//!
//! relaxd turns every scan into the map frame with PX4's heading. A compass near steel (a
//! farm's fences and bars) or an estimator that has not settled leaves that heading off by
//! degrees, and the whole scan turns about the vehicle with it: 10 degrees moves a bar 2 m
//! away by 0.35 m sideways, enough to take the shield's corridor past it. The real PX4 v1.16
//! (SIH) flew the farm 3-19 degrees RMS off its true heading.
//!
//! The aid matches each scan against the survey map with the localizer of localization mode
//! ([`crate::localization::LiveLocalizer`], started at PX4's pose and propagated with PX4's
//! motion between scans) and keeps a filtered difference between the matched heading and
//! PX4's: the **correction**. While the match is tracking, each scan moves the correction by
//! `gain` towards the measured difference; a degraded or lost match leaves it where it is, and
//! a match lost for a second starts again from PX4's pose turned by the correction.
//! Differences under `deadband_deg` count as none, so a good compass is never fought over
//! matching noise. The navigator and the obstacle memory then use PX4's heading plus the
//! correction; the setpoints keep PX4's own heading, so the vehicle never turns for it.
//!
//! Position stays PX4's (GPS): only the heading is corrected. In localization mode the
//! localizer's pose goes to PX4 itself (EKF2 fuses its yaw), so the aid is not used there.
//! Pure: no clock, no I/O.

use crate::frames::wrap_pi;
use crate::localization::{LiveLocalizer, LocalizationConfig, StartPose};
use crate::mapping::localizer::{LocStatus, LocalizerError, LocalizerOptions};
use crate::mapping::map_file::MapImage;
use crate::msg::{Scan, VehicleState};
use serde::{Deserialize, Serialize};

/// The `[heading_aid]` section of the daemon config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeadingAidConfig {
    /// Check PX4's heading against the survey map (`planning.map`) in GPS missions. Default
    /// `true`; it has no effect without a survey map or in localization mode.
    pub enabled: bool,
    /// How far each tracking scan moves the correction towards the measured difference,
    /// `(0, 1]`. Default 0.2: about five scans (one second on the A1) to follow a change.
    pub gain: f64,
    /// A correction smaller than this is applied as zero, degrees, `[0, 20]`. Default 2.
    pub deadband_deg: f64,
    /// The largest correction applied, degrees, `(0, 90]`; a measured difference beyond it is
    /// a wrong match, not a compass, and is ignored. Default 45.
    pub max_correction_deg: f64,
    /// The scan matcher and its divergence rules, as in localization mode.
    pub localizer: LocalizerOptions,
}

impl Default for HeadingAidConfig {
    fn default() -> Self {
        HeadingAidConfig {
            enabled: true,
            gain: 0.2,
            deadband_deg: 2.0,
            max_correction_deg: 45.0,
            localizer: LocalizerOptions::default(),
        }
    }
}

impl HeadingAidConfig {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if !(self.gain > 0.0 && self.gain <= 1.0) {
            p.push(format!(
                "heading_aid.gain must be within (0, 1], got {}",
                self.gain
            ));
        }
        if !(0.0..=20.0).contains(&self.deadband_deg) {
            p.push(format!(
                "heading_aid.deadband_deg must be within [0, 20] degrees, got {}",
                self.deadband_deg
            ));
        }
        if !(self.max_correction_deg > 0.0 && self.max_correction_deg <= 90.0) {
            p.push(format!(
                "heading_aid.max_correction_deg must be within (0, 90] degrees, got {}",
                self.max_correction_deg
            ));
        }
        p.extend(self.localizer.problems("heading_aid.localizer"));
        p
    }
}

/// The aid in flight. See the module doc.
pub struct HeadingAid {
    live: LiveLocalizer,
    cfg: HeadingAidConfig,
    /// The filtered difference, matched heading minus PX4's, radians.
    filtered: f64,
    /// Whether the last scan's match was tracking.
    tracking: bool,
    /// Diverged scans in a row.
    diverged_scans: u32,
}

/// A diverged match starts again from PX4's pose turned by the correction
/// ([`LiveLocalizer::restart`]) after this many scans in a row: about a second on the A1.
const RESTART_AFTER_SCANS: u32 = 5;

impl HeadingAid {
    /// An aid in `map`, whose origin lies at `map_origin_in_local` in PX4's local frame.
    pub fn new(
        map: &MapImage,
        cfg: HeadingAidConfig,
        map_origin_in_local: [f64; 2],
    ) -> Result<Self, LocalizerError> {
        let loc = LocalizationConfig {
            enabled: true,
            land_on_divergence: false,
            start: StartPose::Takeoff,
            localizer: cfg.localizer,
            ..LocalizationConfig::default()
        };
        Ok(HeadingAid {
            live: LiveLocalizer::new(map, loc, map_origin_in_local)?,
            cfg,
            filtered: 0.0,
            tracking: false,
            diverged_scans: 0,
        })
    }

    /// Matches one scan and updates the correction. Returns a line for the ground station
    /// when the match starts or stops tracking.
    pub fn on_scan(&mut self, scan: &Scan, v: &VehicleState) -> Option<String> {
        // The localizer starts at PX4's pose and then follows its own match, moved by PX4's
        // motion between scans: a slow heading error of PX4's does not enter its prior.
        let (l, _) = self.live.on_scan(scan, v);
        let was = self.tracking;
        self.tracking = l.status == LocStatus::Tracking;
        if l.status == LocStatus::Diverged {
            self.diverged_scans += 1;
            if self.diverged_scans >= RESTART_AFTER_SCANS {
                self.diverged_scans = 0;
                self.live.restart(self.filtered);
            }
        } else {
            self.diverged_scans = 0;
        }
        if self.tracking
            && let Some(px4_yaw) = self.live.autopilot_yaw_at_last_scan()
        {
            let measured = wrap_pi(l.pose.yaw - px4_yaw);
            if measured.abs() <= self.cfg.max_correction_deg.to_radians() {
                self.filtered =
                    wrap_pi(self.filtered + self.cfg.gain * wrap_pi(measured - self.filtered));
            }
        }
        (was != self.tracking).then(|| {
            if self.tracking {
                format!(
                    "relax: heading aid tracking the survey map (PX4's heading {:+.1} deg off)",
                    -self.correction().to_degrees()
                )
            } else {
                format!(
                    "relax: heading aid lost the survey map ({:?}); holding the correction at {:+.1} deg",
                    l.status,
                    self.correction().to_degrees()
                )
            }
        })
    }

    /// The correction to add to PX4's heading, radians: zero inside the deadband.
    pub fn correction(&self) -> f64 {
        let max = self.cfg.max_correction_deg.to_radians();
        if self.filtered.abs() < self.cfg.deadband_deg.to_radians() {
            0.0
        } else {
            self.filtered.clamp(-max, max)
        }
    }

    /// Whether the last scan matched the map.
    pub fn tracking(&self) -> bool {
        self.tracking
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::map_file::Cell;
    use crate::msg::ScanSample;
    use crate::time::Timestamp;
    use nalgebra::Vector3;

    const RES: f64 = 0.05;

    /// A 20 m x 14 m yard: walls round it, a shed, a post and a fence stub.
    fn yard() -> MapImage {
        let mut m = MapImage::new(440, 320, RES, [-1.0, -1.0, 0.0], Cell::Free);
        for iy in 0..m.height as i64 {
            for ix in 0..m.width as i64 {
                let (x, y) = m.cell_center(ix, iy);
                let wall = !(0.0..=20.0).contains(&x) || !(0.0..=14.0).contains(&y);
                let shed = (3.0..=6.0).contains(&x) && (9.0..=12.0).contains(&y);
                let post = (14.0..=14.3).contains(&x) && (4.0..=4.3).contains(&y);
                let stub = (10.0..=10.1).contains(&x) && (0.0..=5.0).contains(&y);
                if wall || shed || post || stub {
                    m.set(ix, iy, Cell::Occupied);
                }
            }
        }
        m
    }

    /// One revolution seen from `(x, y)` with the true heading `yaw`: 360 beams marched
    /// through the map.
    fn scan_at(m: &MapImage, x: f64, y: f64, yaw: f64, stamp: Timestamp) -> Scan {
        let samples = (0..360)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 360.0;
                let (dx, dy) = ((yaw + a).cos(), (yaw + a).sin());
                let mut r = 0.0;
                let range = loop {
                    r += 0.01;
                    if r > 12.0 {
                        break 0.0;
                    }
                    let (ix, iy) = (
                        (x + r * dx - m.origin[0]) / RES,
                        (y + r * dy - m.origin[1]) / RES,
                    );
                    if m.get(ix.floor() as i64, iy.floor() as i64) == Some(Cell::Occupied) {
                        break r;
                    }
                };
                ScanSample {
                    angle_rad: a as f32,
                    range_m: range as f32,
                    quality: 47,
                    offset_us: k * 500,
                }
            })
            .collect();
        Scan { stamp, samples }
    }

    /// Flies east along the yard at 1 m/s, PX4's heading off by `px4_error`; returns the
    /// aid's correction after each scan.
    fn fly(px4_error: f64) -> Vec<f64> {
        let m = yard();
        let mut aid = HeadingAid::new(&m, HeadingAidConfig::default(), [0.0, 0.0]).unwrap();
        let true_yaw = 0.3;
        (0..40)
            .map(|k| {
                let t = Timestamp::from_secs_f64(1.0 + k as f64 * 0.18);
                let (x, y) = (7.0 + 0.18 * k as f64, 6.5);
                let v = VehicleState {
                    stamp: t,
                    position_at: Some(t),
                    attitude_at: Some(t),
                    position: Vector3::new(x, y, 2.0),
                    velocity: Vector3::new(1.0, 0.0, 0.0),
                    yaw: wrap_pi(true_yaw + px4_error),
                    armed: true,
                    ..VehicleState::default()
                };
                aid.on_scan(&scan_at(&m, x, y, true_yaw, t), &v);
                aid.correction()
            })
            .collect()
    }

    #[test]
    fn a_wrong_px4_heading_is_corrected_from_the_map() {
        for deg in [12.0_f64, -20.0] {
            let c = fly(deg.to_radians());
            let last = c.last().unwrap().to_degrees();
            assert!(
                (last + deg).abs() < 1.5,
                "PX4 {deg} deg off: correction {last:.2} deg"
            );
        }
    }

    #[test]
    fn a_right_px4_heading_is_left_alone() {
        assert!(fly(0.0).iter().all(|&c| c == 0.0));
    }

    #[test]
    fn bad_values_are_named() {
        let cfg = HeadingAidConfig {
            gain: 0.0,
            deadband_deg: 30.0,
            max_correction_deg: 120.0,
            ..HeadingAidConfig::default()
        };
        let p = cfg.problems().join("\n");
        for key in [
            "heading_aid.gain",
            "heading_aid.deadband_deg",
            "heading_aid.max_correction_deg",
        ] {
            assert!(p.contains(key), "{p}");
        }
    }
}
