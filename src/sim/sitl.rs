//! The SITL core: one world, one vehicle, one PX4 stand-in and one RPLiDAR, stepped together in
//! simulated time. Pure: the real-time server ([`super::server`]) and the lockstep harness
//! ([`super::lockstep`]) both drive this same struct, so the vehicle and world code is one.
//!
//! Frames: the world (scenario) frame is ENU; PX4's local frame has its origin at the scenario's
//! start point with the same axes (as an EKF origin at the takeoff point would), so
//! `world = local + start`.

use super::lidar_model::{LidarModel, LidarPose};
use super::px4::{LinkId, Px4, Px4Params, Px4Sim};
use super::rplidar::{DeviceOptions, RangeSource, RplidarDevice};
use super::scenario::Scenario;
use super::vehicle::{Vehicle, VehicleParams};
use super::world::World;
use crate::time::Timestamp;
use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use nalgebra::Vector3;
use serde::Serialize;
use std::time::Duration;

/// A collision of the vehicle's body with an obstacle.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Collision {
    /// Simulated time, seconds.
    pub t_s: f64,
    /// World position, metres.
    pub at: [f64; 2],
    /// The obstacle's name.
    pub obstacle: String,
    /// Whether the obstacle was on the survey map.
    pub surveyed: bool,
}

/// SITL settings beyond the scenario.
#[derive(Clone, Debug)]
pub struct SitlOptions {
    /// Physics step.
    pub physics_dt: Duration,
    /// PX4 parameters.
    pub px4: Px4Params,
    /// PX4 stand-in settings that are not parameters (estimator errors, origin, ...).
    pub px4_sim: Px4Sim,
    /// The lidar device.
    pub lidar: DeviceOptions,
    /// The lidar's noise stream is seeded with `seed ^ lidar_salt`. The default
    /// [`LIDAR_SALT`] is the noise every SITL figure in BENCHMARKS.md was measured (and every
    /// setting tuned) on; another salt flies the same scenario, obstacles and PX4 noise with
    /// lidar noise nothing was tuned on.
    pub lidar_salt: u64,
}

/// The default [`SitlOptions::lidar_salt`].
pub const LIDAR_SALT: u64 = 0x5eed_1da2;

impl Default for SitlOptions {
    fn default() -> Self {
        SitlOptions {
            physics_dt: Duration::from_millis(4),
            px4: Px4Params::default(),
            px4_sim: Px4Sim::default(),
            lidar: DeviceOptions::default(),
            lidar_salt: LIDAR_SALT,
        }
    }
}

/// The simulated vehicle, world and sensors. See the module doc.
pub struct Sitl {
    scenario: Scenario,
    world: World,
    vehicle: Vehicle,
    px4: Px4,
    lidar: RplidarDevice,
    model: LidarModel,
    now: Timestamp,
    physics_dt: Duration,
    start: [f64; 2],
    track: Vec<[f64; 2]>,
    path_m: f64,
    collisions: Vec<Collision>,
    reached_at: Option<Timestamp>,
    was_armed: bool,
    next_truth: Timestamp,
}

struct WorldRanges<'a> {
    world: &'a World,
    model: &'a mut LidarModel,
    pose: LidarPose,
}

impl RangeSource for WorldRanges<'_> {
    fn measure(&mut self, _t: Timestamp, angle_ccw_rad: f64) -> (f32, u8) {
        self.model.measure(self.world, &self.pose, angle_ccw_rad)
    }
}

impl Sitl {
    /// A fresh simulation of `scenario` with its random obstacles drawn from `seed`.
    pub fn new(scenario: Scenario, seed: u64, opts: SitlOptions) -> Self {
        let world = scenario.world(seed);
        let start = [scenario.start.x, scenario.start.y];
        let mut vehicle_params = VehicleParams {
            radius_m: scenario.vehicle.radius,
            ..VehicleParams::default()
        };
        vehicle_params.max_speed_xy = scenario.vehicle.max_speed;
        let vehicle = Vehicle::new(vehicle_params, Vector3::zeros(), scenario.start.yaw);
        let model = LidarModel::new(scenario.lidar.clone(), seed ^ opts.lidar_salt);
        Sitl {
            px4: Px4::with_sim(opts.px4.clone(), opts.px4_sim.clone()),
            lidar: RplidarDevice::new(opts.lidar.clone()),
            model,
            world,
            vehicle,
            now: Timestamp::ZERO,
            physics_dt: opts.physics_dt,
            start,
            track: vec![start],
            path_m: 0.0,
            collisions: Vec::new(),
            reached_at: None,
            was_armed: false,
            next_truth: Timestamp::ZERO,
            scenario,
        }
    }

    /// Simulated time.
    pub fn now(&self) -> Timestamp {
        self.now
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The world with this seed's obstacles.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The vehicle (PX4 local frame).
    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// The true horizontal pose (PX4 local frame, ENU): the ground truth a mapper's or
    /// localizer's trajectory is scored against.
    pub fn true_pose(&self) -> crate::msg::Pose2 {
        crate::msg::Pose2 {
            x: self.vehicle.position.x,
            y: self.vehicle.position.y,
            yaw: self.vehicle.yaw,
        }
    }

    /// The PX4 stand-in.
    pub fn px4(&self) -> &Px4 {
        &self.px4
    }

    /// The target in PX4's local frame (what the companion is told to fly to).
    pub fn target_local(&self) -> [f64; 2] {
        [
            self.scenario.target.x - self.start[0],
            self.scenario.target.y - self.start[1],
        ]
    }

    /// The vehicle's position in the world frame.
    pub fn position_world(&self) -> Vector3<f64> {
        let p = self.vehicle.position;
        Vector3::new(p.x + self.start[0], p.y + self.start[1], p.z)
    }

    /// Horizontal distance from the vehicle to the target, metres.
    pub fn distance_to_target(&self) -> f64 {
        let p = self.position_world();
        (p.x - self.scenario.target.x).hypot(p.y - self.scenario.target.y)
    }

    /// The flown track in the world frame.
    pub fn track(&self) -> &[[f64; 2]] {
        &self.track
    }

    /// Horizontal path length flown, metres.
    pub fn path_m(&self) -> f64 {
        self.path_m
    }

    /// Collisions so far.
    pub fn collisions(&self) -> &[Collision] {
        &self.collisions
    }

    /// When the vehicle first came within the scenario's reach radius of the target.
    pub fn reached_at(&self) -> Option<Timestamp> {
        self.reached_at
    }

    /// Whether the vehicle has been armed and is now disarmed on the ground (a flight ended).
    pub fn flight_over(&self) -> bool {
        self.was_armed && !self.px4.armed()
    }

    /// Whether the vehicle was ever armed.
    pub fn was_armed(&self) -> bool {
        self.was_armed
    }

    /// Advances physics, PX4 and the ground truth to `t` in fixed steps.
    pub fn advance_to(&mut self, t: Timestamp) {
        while self.now + self.physics_dt <= t {
            self.step_physics();
        }
    }

    fn step_physics(&mut self) {
        let dt = self.physics_dt;
        self.now += dt;
        let now = self.now;
        self.px4.update(now, &self.vehicle);
        let target = self.px4.control_target();
        let before = self.position_world();
        self.vehicle
            .step(dt.as_secs_f64(), &target, self.px4.armed());
        self.was_armed |= self.px4.armed();
        let p = self.position_world();
        let step = (p.x - before.x).hypot(p.y - before.y);
        if step > 0.0 {
            self.path_m += step;
            let last = self.track.last().copied().unwrap_or([p.x, p.y]);
            if (p.x - last[0]).hypot(p.y - last[1]) >= 0.1 {
                self.track.push([p.x, p.y]);
            }
        }
        if self.reached_at.is_none() && self.distance_to_target() <= self.scenario.reach_radius {
            self.reached_at = Some(now);
        }
        if !self.vehicle.crashed
            && let Some(idx) = self
                .world
                .collision([p.x, p.y], self.scenario.vehicle.radius)
        {
            let ob = &self.world.obstacles()[idx];
            let what = format!("collision with {} at ({:.2}, {:.2})", ob.name, p.x, p.y);
            self.collisions.push(Collision {
                t_s: now.as_secs_f64(),
                at: [p.x, p.y],
                obstacle: ob.name.clone(),
                surveyed: ob.surveyed,
            });
            self.vehicle.crashed = true;
            self.px4.crash(now, &what);
        }
        if now >= self.next_truth {
            self.next_truth = now + Duration::from_millis(500);
            let truth = super::px4::GroundTruth {
                distance_to_target_m: self.distance_to_target(),
                collisions: self.collisions.len() as u32,
                position: p,
            };
            self.px4.set_ground_truth(now, truth);
        }
    }

    /// A MAVLink message arriving at PX4 on `link`.
    pub fn px4_receive(&mut self, link: LinkId, header: MavHeader, msg: &MavMessage) {
        self.px4.handle_message(self.now, link, header, msg);
    }

    /// The next MAVLink message PX4 sends, and on which link.
    pub fn px4_poll_transmit(&mut self) -> Option<(LinkId, MavMessage)> {
        self.px4.poll_transmit(self.now)
    }

    /// Request bytes from the host arriving at the lidar.
    pub fn lidar_receive(&mut self, bytes: &[u8]) {
        self.lidar.handle_bytes(self.now, bytes);
    }

    /// Fault injection: the lidar stops sending anything (a cable fault) while `silent`.
    pub fn lidar_set_silent(&mut self, silent: bool) {
        self.lidar.set_silent(silent);
    }

    /// The lidar's motor line (DTR) as the host drives it.
    pub fn lidar_set_motor(&mut self, on: bool) {
        self.lidar.set_motor(self.now, on);
    }

    /// Bytes the lidar sends by now, sampling the world from the lidar's pose: the vehicle's,
    /// moved and turned by the scenario's `[lidar] mount`.
    pub fn lidar_poll_output(&mut self) -> Vec<u8> {
        /// The world as a turned or upside-down A1 sees it: the device asks at an angle in its
        /// own frame, the beam leaves at the body bearing the mount gives that angle.
        struct Mounted<'a> {
            ranges: WorldRanges<'a>,
            mount: crate::frames::LidarMount,
        }
        impl RangeSource for Mounted<'_> {
            fn measure(&mut self, t: Timestamp, angle_ccw_rad: f64) -> (f32, u8) {
                let bearing = self.mount.beam_bearing_of_sensor_ccw(angle_ccw_rad);
                self.ranges.measure(t, bearing)
            }
        }
        let p = self.position_world();
        let pose = LidarPose {
            x: p.x,
            y: p.y,
            z: p.z,
            roll: self.vehicle.roll,
            pitch: self.vehicle.pitch,
            yaw: self.vehicle.yaw,
        };
        let mount = self.scenario.lidar.mount;
        if mount.is_identity() {
            let mut src = WorldRanges {
                world: &self.world,
                model: &mut self.model,
                pose,
            };
            return self.lidar.poll_output(self.now, &mut src);
        }
        let [x_m, y_m] = mount.offset_m();
        let mut src = Mounted {
            ranges: WorldRanges {
                world: &self.world,
                model: &mut self.model,
                pose: pose.offset_in_body(x_m, y_m),
            },
            mount,
        };
        self.lidar.poll_output(self.now, &mut src)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A revolution of readings from the SITL's lidar model at a fixed pose in the farm, and
    /// the number of obstacles in its world.
    fn readings(salt: u64) -> (Vec<(f32, u8)>, usize) {
        let farm = Scenario::builtin("farm").expect("built in");
        let opts = SitlOptions {
            lidar_salt: salt,
            ..SitlOptions::default()
        };
        let mut sitl = Sitl::new(farm, 3, opts);
        let pose = LidarPose {
            x: 20.0,
            y: 0.0,
            z: 2.5,
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.3,
        };
        let out = (0..360)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 360.0;
                sitl.model.measure(&sitl.world, &pose, a)
            })
            .collect();
        (out, sitl.world.obstacles().len())
    }

    #[test]
    fn another_lidar_salt_is_other_noise_on_the_same_world() {
        let (a, n) = readings(LIDAR_SALT);
        let (again, _) = readings(LIDAR_SALT);
        let (b, m) = readings(0x1234_5678);
        assert_eq!(a, again, "the same salt, the same readings");
        assert_eq!(n, m, "the same obstacles");
        // The same returns, each with its own noise: a reading at all in the same beams
        // (dropouts and spurious returns aside) and different ranges.
        let both = a.iter().zip(&b).filter(|(x, y)| x.0 > 0.0 && y.0 > 0.0);
        let (mut same, mut differ) = (0, 0);
        for (x, y) in both {
            if (x.0 - y.0).abs() < 0.5 {
                differ += (x.0 != y.0) as usize;
                same += 1;
            }
        }
        assert!(same > 50, "{same} beams return in both");
        assert!(differ * 10 > same * 9, "{differ} of {same} differ");
    }
}
