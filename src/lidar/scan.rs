//! Per-revolution assembly: standard scan nodes and express capsules in, one [`Scan`] per
//! revolution out. Pure: every input carries its arrival time.
//!
//! - Standard nodes: a revolution starts at a node with S = 1. Nodes before the first S = 1 are
//!   a partial revolution and are dropped.
//! - Express capsules: capsule n's 32 samples lie at `start(n) + k·Δ/32 − dθ/8` with
//!   `Δ = (start(n+1) − start(n)) mod 360`, so capsule n is decoded when n+1 arrives. A revolution
//!   starts where the interpolated angle wraps past 360°; samples before the first wrap are
//!   dropped. A capsule spanning more than [`MAX_CAPSULE_SPAN_DEG`] (a lost capsule or a restart)
//!   is not interpolated but dropped. The device sends a capsule once its samples are measured,
//!   so sample k of capsule n is stamped `arrival(n) − (32 − k)·(arrival(n+1) − arrival(n))/32`.
//!
//! Each reading (the A1's clockwise degrees, its range) becomes a body-frame bearing
//! (counter-clockwise radians from the nose) and range from the vehicle's reference point with
//! [`frames::LidarMount::reading_to_body`], the lidar's mounting (0 = no return). With the default
//! mount that is [`frames::lidar_cw_deg_to_ccw_rad`] and the range as read. `Scan::stamp` is the
//! time of the first sample; `offset_us` is each sample's time after it.

use crate::frames;
use crate::lidar::codec::{CABINS, ExpressCapsule, ScanNode};
use crate::msg::{Scan, ScanSample};
use crate::time::Timestamp;

/// Largest angle an express capsule may span before it is taken for a gap (degrees). At the A1's
/// 4000 samples/s one capsule spans 32 samples, about 16° at 5.5 Hz and 29° at 10 Hz.
pub const MAX_CAPSULE_SPAN_DEG: f64 = 90.0;

/// A revolution longer than this many samples is emitted anyway (the S flag was lost).
pub const MAX_SAMPLES_PER_SCAN: usize = 8192;

/// Assembles revolutions. One per lidar; call [`ScanAssembler::reset`] when the scan restarts.
#[derive(Debug, Default)]
pub struct ScanAssembler {
    current: Option<Scan>,
    /// Previous express capsule and its arrival time (decoded when the next one arrives).
    prev_capsule: Option<(Timestamp, ExpressCapsule)>,
    /// Last interpolated express angle, clockwise degrees in `[0, 360)`, for wrap detection.
    last_express_angle: Option<f64>,
    /// Capsules dropped as gaps.
    dropped_capsules: u64,
    /// How the lidar sits on the vehicle.
    mount: frames::LidarMount,
}

impl ScanAssembler {
    /// An assembler waiting for the start of a revolution, for a lidar at the vehicle's
    /// reference point, upright, its 0° on the nose.
    pub fn new() -> Self {
        Self::default()
    }

    /// An assembler whose scans are in the body frame of a lidar mounted as `mount`.
    pub fn with_mount(mount: frames::LidarMount) -> Self {
        ScanAssembler {
            mount,
            ..Self::default()
        }
    }

    /// Forgets the revolution in progress (after STOP or a restart).
    pub fn reset(&mut self) {
        self.current = None;
        self.prev_capsule = None;
        self.last_express_angle = None;
    }

    /// Express capsules dropped because they spanned too large an angle.
    pub fn dropped_capsules(&self) -> u64 {
        self.dropped_capsules
    }

    fn add_sample(&mut self, t: Timestamp, angle_cw_deg: f64, range_m: f32, quality: u8) {
        if let Some(scan) = self.current.as_mut() {
            let (bearing, range) = self.mount.reading_to_body(angle_cw_deg, range_m as f64);
            scan.samples.push(ScanSample {
                angle_rad: bearing as f32,
                range_m: range as f32,
                quality,
                offset_us: t.0.saturating_sub(scan.stamp.0).min(u32::MAX as u64) as u32,
            });
        }
    }

    /// Starts a new revolution at `t`, returning the finished one (if it has samples).
    fn begin(&mut self, t: Timestamp) -> Option<Scan> {
        let done = self.current.replace(Scan {
            stamp: t,
            samples: Vec::with_capacity(512),
        });
        done.filter(|s| !s.samples.is_empty())
    }

    /// The revolution is too long to be real: emit it as is and keep collecting.
    fn overflow(&mut self, t: Timestamp) -> Option<Scan> {
        if self
            .current
            .as_ref()
            .is_some_and(|s| s.samples.len() >= MAX_SAMPLES_PER_SCAN)
        {
            self.begin(t)
        } else {
            None
        }
    }

    /// Adds a standard scan node that arrived at `now`; returns the revolution it completed.
    pub fn push_node(&mut self, now: Timestamp, node: ScanNode) -> Option<Scan> {
        let done = if node.start {
            self.begin(now)
        } else {
            self.overflow(now)
        };
        self.add_sample(
            now,
            node.angle_deg(),
            node.distance_m() as f32,
            if node.distance_q2 == 0 {
                0
            } else {
                node.quality
            },
        );
        done
    }

    /// Adds an express capsule that arrived at `now`; returns a revolution completed by the
    /// samples of the previous capsule (at most one: a capsule spans far less than 360°).
    pub fn push_capsule(&mut self, now: Timestamp, capsule: ExpressCapsule) -> Option<Scan> {
        if capsule.start {
            // First capsule of a new scan: nothing before it belongs to the same sweep.
            self.reset();
        }
        let (t_prev, prev) = self.prev_capsule.replace((now, capsule))?;
        let a0 = prev.start_angle_deg();
        let span = (capsule.start_angle_deg() - a0).rem_euclid(360.0);
        if span > MAX_CAPSULE_SPAN_DEG || span == 0.0 {
            self.dropped_capsules += 1;
            self.last_express_angle = None;
            return None;
        }
        let period_us = now.0.saturating_sub(t_prev.0) as f64;
        let n = (CABINS * 2) as f64;
        let mut done = None;
        for (i, cabin) in prev.cabins.iter().enumerate() {
            for j in 0..2 {
                let k = (2 * i + j) as f64;
                let nominal = (a0 + k * span / n).rem_euclid(360.0);
                let angle = (nominal - cabin.d_theta_q3[j] as f64 / 8.0).rem_euclid(360.0);
                let t_us = t_prev.0 as f64 - (n - k) * period_us / n;
                let t = Timestamp(t_us.max(0.0).round() as u64);
                let wrapped = self.last_express_angle.is_some_and(|last| nominal < last);
                self.last_express_angle = Some(nominal);
                if wrapped {
                    if let Some(s) = self.begin(t) {
                        done = Some(s);
                    }
                } else if let Some(s) = self.overflow(t) {
                    done = Some(s);
                }
                let mm = cabin.distance_mm[j];
                self.add_sample(t, angle, mm as f32 / 1000.0, 0);
            }
        }
        done
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::codec::Cabin;

    #[test]
    fn standard_nodes_make_one_scan_per_revolution() {
        let mut a = ScanAssembler::new();
        let mut scans = Vec::new();
        let mut t = 1_000_000u64;
        // Half a revolution before the first start flag is dropped.
        for rev in 0..4 {
            for k in 0..360u16 {
                let start = k == 0 && rev > 0;
                let node = ScanNode {
                    start,
                    quality: 30,
                    angle_q6: ((k as u32 + if rev == 0 { 180 } else { 0 }) % 360 * 64) as u16,
                    distance_q2: if k == 90 { 0 } else { 8000 },
                };
                t += 500;
                if let Some(s) = a.push_node(Timestamp(t), node) {
                    scans.push(s);
                }
            }
        }
        assert_eq!(scans.len(), 2);
        let s = &scans[0];
        assert_eq!(s.samples.len(), 360);
        assert_eq!(s.samples[0].angle_rad, 0.0);
        // 90° clockwise is 270° counter-clockwise.
        let s90 = s.samples[90];
        assert!((s90.angle_rad as f64 - 1.5 * std::f64::consts::PI).abs() < 1e-5);
        assert_eq!(s90.range_m, 0.0);
        assert_eq!(s90.quality, 0);
        assert_eq!(s.samples[1].range_m, 2.0);
        assert_eq!(s.samples[359].offset_us, 359 * 500);
        assert_eq!(scans[1].stamp.0, s.stamp.0 + 360 * 500);
    }

    fn capsule(start: bool, angle_deg: f64, mm: u16, dtheta: u8) -> ExpressCapsule {
        ExpressCapsule {
            start,
            start_angle_q6: (angle_deg * 64.0).round() as u16,
            cabins: [Cabin {
                distance_mm: [mm, mm],
                d_theta_q3: [dtheta, dtheta],
            }; CABINS],
        }
    }

    #[test]
    fn express_angles_interpolate_between_capsules_and_wrap() {
        let mut a = ScanAssembler::new();
        let mut scans = Vec::new();
        // 16° per capsule, starting at 300°: wraps after 4 capsules (364°).
        let step = 16.0;
        let mut angle = 300.0;
        for n in 0..60 {
            let t = Timestamp(1_000_000 + n * 8000);
            if let Some(s) = a.push_capsule(t, capsule(n == 0, angle, 2500, 8)) {
                scans.push(s);
            }
            angle = (angle + step) % 360.0;
        }
        assert!(scans.len() >= 2, "{} scans", scans.len());
        let s = &scans[0];
        // 360 / 16 capsules × 32 samples = 720 samples per revolution.
        assert_eq!(s.samples.len(), 720);
        for (k, smp) in s.samples.iter().enumerate() {
            // Nominal angle k·0.5°, minus dθ = 8/8 = 1°.
            let want = frames::lidar_cw_deg_to_ccw_rad(k as f64 * 0.5 - 1.0);
            let err = (smp.angle_rad as f64 - want).abs();
            let err = err.min(std::f64::consts::TAU - err);
            assert!(err < 1e-4, "sample {k}: {} vs {want}", smp.angle_rad);
            assert_eq!(smp.range_m, 2.5);
            assert_eq!(smp.offset_us, (k as u32) * 250);
        }
    }

    #[test]
    fn a_mounted_lidars_scan_is_in_the_body_frame() {
        // GIVEN an A1 turned 90° left, upside down, 0.1 m forward and 0.05 m left, and one
        // revolution of standard nodes all reading 2 m
        let mount = frames::LidarMount {
            yaw_deg: 90.0,
            upside_down: true,
            x_m: 0.1,
            y_m: 0.05,
        };
        let revolution = |a: &mut ScanAssembler| {
            let mut out = None;
            for rev in 0..2 {
                for k in 0..360u16 {
                    let node = ScanNode {
                        start: k == 0,
                        quality: 30,
                        angle_q6: k * 64,
                        distance_q2: if k == 7 { 0 } else { 8000 },
                    };
                    let t = Timestamp(1_000_000 + (rev * 360 + k as u64) * 500);
                    out = out.or(a.push_node(t, node));
                }
            }
            out.expect("one revolution")
        };
        let plain = revolution(&mut ScanAssembler::new());
        let s = revolution(&mut ScanAssembler::with_mount(mount));
        // THEN every sample is the mount's conversion of the reading, the times unchanged
        for (k, (smp, p)) in s.samples.iter().zip(&plain.samples).enumerate() {
            let r = if k == 7 { 0.0 } else { 2.0 };
            let (b, range) = mount.reading_to_body(k as f64, r);
            assert_eq!((smp.angle_rad, smp.range_m), (b as f32, range as f32));
            assert_eq!(smp.offset_us, p.offset_us);
        }
        // AND the A1's 0° (its forward mark, pointing left) is 2 m left of the A1
        let (x, y) = (
            s.samples[0].range_m * s.samples[0].angle_rad.cos(),
            s.samples[0].range_m * s.samples[0].angle_rad.sin(),
        );
        assert!((x - 0.1).abs() < 1e-5 && (y - 2.05).abs() < 1e-5, "{x} {y}");
        // AND the dropout stays a dropout
        assert_eq!(s.samples[7].range_m, 0.0);
        assert_ne!(s.samples[7].angle_rad, plain.samples[7].angle_rad);
    }

    #[test]
    fn express_gap_is_dropped_not_interpolated() {
        let mut a = ScanAssembler::new();
        a.push_capsule(Timestamp(0), capsule(true, 0.0, 1000, 0));
        a.push_capsule(Timestamp(8000), capsule(false, 180.0, 1000, 0));
        assert_eq!(a.dropped_capsules(), 1);
    }
}
